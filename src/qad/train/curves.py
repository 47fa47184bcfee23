"""Learning curves read back from a run's ``log.jsonl``: the validation metric against iterations and against
training seconds, and the plateau the trainer's ``patience`` rule finds on them."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..data.annotations import read_jsonl
from ..errors import DataError


@dataclass(frozen=True)
class CurvePoint:
    """One validation: ``iter`` (cumulative over a run's stages), ``seconds`` of training before it (summed over
    resumes and stages), and the metric values logged there (``{"val_unseen/sr": 31.5, ...}``)."""

    iter: int
    seconds: float
    values: dict


@dataclass(frozen=True)
class Plateau:
    """Where a curve stopped improving: the best validation (by ``keys``, compared in order) and whether at
    least ``patience`` validations came after it without beating it (``reached``)."""

    iter: int
    seconds: float
    values: dict
    reached: bool
    validations_after: int


def run_logs(run: str | os.PathLike) -> list[Path]:
    """A run folder's training logs in the order they ran: a distillation's ``pretrain/`` and ``finetune/`` (a
    shipped student keeps its fine-tuning log as its own ``log.jsonl``), or the run's own ``log.jsonl``."""
    run = Path(run)
    first = [run / "pretrain" / "log.jsonl"] if (run / "pretrain" / "log.jsonl").is_file() else []
    for last in (run / "finetune" / "log.jsonl", run / "log.jsonl"):
        if last.is_file():
            return first + [last]
    raise DataError(run, "no log.jsonl (nor pretrain/ and finetune/ logs): not a training run folder")


def learning_curve(run: str | os.PathLike, prefix: str = "val_unseen/") -> list[CurvePoint]:
    """The validations of a run (all its stages), each with the metrics whose names start with ``prefix``.

    Seconds are the training records' ``elapsed``, which restart at 0 on a resume: each restart adds the time
    reached before it, so a resumed run counts what it trained (not the time it was stopped)."""
    points: list[CurvePoint] = []
    iter_offset, seconds_offset = 0, 0.0
    for path in run_logs(run):
        last_iter, last_elapsed, stage_seconds = 0, 0.0, 0.0
        for n, rec in enumerate(read_jsonl(path), 1):
            if not isinstance(rec, dict) or not isinstance(rec.get("iter"), int | float):
                raise DataError(path, 'each line must be an object with a numeric "iter"', record=f"line {n}")
            it = int(rec["iter"])
            elapsed = rec.get("elapsed")
            if isinstance(elapsed, int | float) and math.isfinite(elapsed):
                if elapsed < last_elapsed:  # a resume: its clock starts again
                    stage_seconds += last_elapsed
                last_elapsed = float(elapsed)
            values = {k: float(v) for k, v in rec.items() if k.startswith(prefix) and isinstance(v, int | float)}
            if values:
                points.append(CurvePoint(iter_offset + it, seconds_offset + stage_seconds + last_elapsed, values))
            last_iter = max(last_iter, it)
        iter_offset += last_iter
        seconds_offset += stage_seconds + last_elapsed
    return points


def plateau(curve: list[CurvePoint], keys: tuple[str, ...], patience: int) -> Plateau:
    """The best point of ``curve`` by ``keys`` (the first one that reached it, as ``best/`` keeps), and whether
    ``patience`` validations followed without beating it: the trainer's stopping rule, applied after the fact."""
    scored = [p for p in curve if all(k in p.values for k in keys)]
    if not scored:
        raise DataError("<curve>", f"no validation logged {', '.join(keys)}")
    best = 0
    for i, p in enumerate(scored):
        if [p.values[k] for k in keys] > [scored[best].values[k] for k in keys]:
            best = i
    after = len(scored) - 1 - best
    b = scored[best]
    return Plateau(b.iter, b.seconds, b.values, after >= patience, after)
