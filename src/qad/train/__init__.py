"""Training: one loop for pretraining, fine-tuning and distillation, and the library API over it.

``qad.train.run``, ``qad.train.distill`` and ``qad.train.predict`` (``qad.train.runs``) take typed configs;
``qad.train.make_train_config`` builds a ``TrainConfig`` from a recipe of ``TRAIN_PRESETS``. They load on first use,
so that importing the configs (as the command line does to list its choices) stays light. The package itself is
callable: ``qad.train(...)`` (``from qad import train``) is ``qad.train.run(...)``.
"""

import sys
import types

_RUNS = ("run", "distill", "predict", "load_run_model", "checkpoint_dir")
_CONFIG = ("TrainConfig", "TRAIN_PRESETS", "make_train_config", "train_options")


def __getattr__(name: str):
    if name in _RUNS:
        from . import runs

        return getattr(runs, name)
    if name in _CONFIG:
        from . import config

        return getattr(config, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _CallablePackage(types.ModuleType):
    """``qad.train`` as the façade's ``train``: calling the package runs one training stage (``runs.run``)."""

    def __call__(self, *args, **kwargs):
        from .runs import run

        return run(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage
