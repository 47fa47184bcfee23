"""The environment a model's episodes run in: ``env_for`` builds the ``NavEnv`` over a dataset's graphs, features
and objects with the heading rule the models' weights learnt under (``NavigatorConfig.heading_rule``)."""

from __future__ import annotations

from ..env.env import NavEnv
from ..errors import ConfigError


def heading_rule_of(*models) -> str:
    """The one heading rule of ``models`` (navigators, or anything with a ``config`` of one); models that learnt
    under different rules cannot share an episode (a student follows its teacher's states): refused."""
    rules = {model.config.heading_rule for model in models}
    if len(rules) > 1:
        raise ConfigError(
            f"these models learnt under different heading rules ({', '.join(sorted(rules))}): a teacher and the "
            "student that follows its states must share one (NavigatorConfig.heading_rule)"
        )
    return rules.pop() if rules else "exact"


def env_for(data, max_steps: int, *models) -> NavEnv:
    """A ``NavEnv`` over ``data`` (its ``graphs``, ``features``, ``objects``) of at most ``max_steps`` decisions,
    turning the agent by ``models``' heading rule (``heading_rule_of``)."""
    return NavEnv(
        data.graphs, data.features, max_steps=max_steps, objects=data.objects, heading_rule=heading_rule_of(*models)
    )
