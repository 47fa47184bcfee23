"""qad: Query, Align, and Distill for efficient vision-and-language navigation.

The library in a few names (imported on first use)::

    from qad import Navigator, get_config, make_train_config, train, distill, load_run, predict, evaluate

``train(out, make_train_config("cpu", iters=...), "teacher-small", data_root=...)`` runs a training stage,
``distill(out, teacher_run, "student-small", make_train_config("cpu-student", iters=...))`` distils (both return
typed results: ``qad.train.runs.RunResult``, ``DistillResult``; ``qad.train.plan`` holds the plans they run),
``load_run(run)`` gives a run's model,
``predict(run, split, out)`` writes its predictions, ``evaluate(predictions, split, data_root)`` scores them.
``Navigator.from_pretrained`` takes a checkpoint folder or a run folder (its best/, else last/).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_FACADE = {
    "Navigator": ("qad.models", "Navigator"),
    "NavigatorConfig": ("qad.models", "NavigatorConfig"),
    "get_config": ("qad.models", "get_config"),
    "list_presets": ("qad.models", "list_presets"),
    "TrainConfig": ("qad.train.config", "TrainConfig"),
    "make_train_config": ("qad.train.config", "make_train_config"),
    "train": ("qad", "train"),  # the package qad.train, callable: qad.train.runs.train
    "distill": ("qad.train.runs", "distill_student"),
    "load_run": ("qad.train.runs", "load_run_model"),
    "predict": ("qad.train.runs", "predict"),
    "evaluate": ("qad.eval.scoring", "evaluate_split_predictions"),
}
__all__ = ["__version__", *_FACADE]


def __getattr__(name: str) -> Any:
    if name not in _FACADE:
        raise AttributeError(f"module 'qad' has no attribute {name!r}")
    module, attr = _FACADE[name]
    if module == "qad":
        return importlib.import_module(f"qad.{attr}")
    return getattr(importlib.import_module(module), attr)
