"""Training: one loop for pretraining, fine-tuning and distillation, and the library API over it.

``qad.train.run`` and ``qad.train.runs.distill`` run a plan (``qad.train.plan``: ``plan_run``,
``RunPlan.from_run``, ``plan_distill``) and return typed results (``qad.train.distill`` is the module of the
distillation losses, NTD and KL, so the plan's runner keeps its module's name); ``qad.train.train`` and
``qad.train.distill_student`` build the plan from typed arguments first; ``qad.train.predict`` writes a run's
predictions. ``qad.train.make_train_config`` builds a ``TrainConfig`` from a recipe of ``TRAIN_PRESETS``. They load
on first use, so that importing the configs (as the command line does to list its choices) stays light. The package
itself is callable: ``qad.train(...)`` (``from qad import train``) is ``qad.train.runs.train(...)``.
"""

import sys
import types

_RUNS = ("run", "train", "distill_student", "predict", "load_run_model", "RunResult", "DistillResult")
_PLAN = ("RunPlan", "DistillPlan", "ModelSource", "FeatureFiles", "plan_run", "plan_distill", "checkpoint_dir")
_CONFIG = ("TrainConfig", "TRAIN_PRESETS", "make_train_config", "train_options")


def __getattr__(name: str):
    if name in _RUNS:
        from . import runs

        return getattr(runs, name)
    if name in _PLAN:
        from . import plan

        return getattr(plan, name)
    if name in _CONFIG:
        from . import config

        return getattr(config, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _CallablePackage(types.ModuleType):
    """``qad.train`` as the façade's ``train``: calling the package plans and runs one training stage
    (``runs.train``)."""

    def __call__(self, *args, **kwargs):
        from .runs import train

        return train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage
