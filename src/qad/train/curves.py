"""Learning curves read back from a run's ``log.jsonl``: the validation metric against iterations and against
training seconds, and the plateau the trainer's ``patience`` rule finds on them."""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from ..data.annotations import read_jsonl
from ..errors import DataError
from ..paths import read_json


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


def lineage(run: str | os.PathLike) -> list[tuple[Path, int | None]]:
    """The logs a run's weights come from, oldest first, each with the last iteration that led to them (None:
    all): a run started with ``--init`` from another run continues that run's curve up to the checkpoint it
    took (``best/`` at its iteration, say), then its own logs."""
    run = Path(run)
    own: list[tuple[Path, int | None]] = [(log, None) for log in run_logs(run)]
    info = run / "run.json"
    init = read_json(info).get("init") if info.is_file() else None
    if not isinstance(init, str) or not init:
        return own
    source = Path(init)
    if source.resolve().is_relative_to(run.resolve()):  # a distillation's fine-tuning starts from its own pretraining
        return own
    state = _checkpoint_state(source)
    parent = source if (source / "run.json").is_file() else source.parent
    if state is None or not (parent / "run.json").is_file():
        print(
            f"qad: note: {run} started from {init}, whose run record or checkpoint state is not there to read: "
            "its curve starts at its own first iteration",
            file=sys.stderr,
            flush=True,
        )
        return own
    ancestors = lineage(parent)
    cap = state.get("iter")
    if isinstance(cap, int) and ancestors:
        ancestors[-1] = (ancestors[-1][0], cap)
    return ancestors + own


def _checkpoint_state(source: Path) -> dict | None:
    """The trainer state of the checkpoint an ``--init`` took (a run folder's ``best/``, else ``last/``, or a
    checkpoint folder itself); None when there is none to read."""
    for folder in (source / "best", source / "last", source):
        if (folder / "trainer_state.json").is_file():
            return read_json(folder / "trainer_state.json")
    return None


def lineage_records(run: str | os.PathLike):
    """The records of the logs a run's weights come from (``lineage``: oldest first, each up to the checkpoint
    taken), as one log: ``iter`` counted from the first run's start, ``elapsed`` the training seconds since then
    (each resume's restarted clock and each earlier run's time added). Yields ``(log, record)``."""
    iter_offset, seconds_offset = 0, 0.0
    for path, cap in lineage(run):
        last_iter, last_elapsed, stage_seconds = 0, 0.0, 0.0
        for n, rec in enumerate(read_jsonl(path), 1):
            if not isinstance(rec, dict) or not isinstance(rec.get("iter"), int | float):
                raise DataError(path, 'each line must be an object with a numeric "iter"', record=f"line {n}")
            it = int(rec["iter"])
            if cap is not None and it > cap:
                continue
            rec = {**rec, "iter": iter_offset + it}
            elapsed = rec.get("elapsed")
            if isinstance(elapsed, int | float) and math.isfinite(elapsed):
                if elapsed < last_elapsed:  # a resume: its clock starts again
                    stage_seconds += last_elapsed
                last_elapsed = float(elapsed)
                rec["elapsed"] = seconds_offset + stage_seconds + last_elapsed
            yield path, rec
            last_iter = max(last_iter, it)
        iter_offset += last_iter if cap is None else cap
        seconds_offset += stage_seconds + last_elapsed


def learning_curve(run: str | os.PathLike, prefix: str = "val_unseen/") -> list[CurvePoint]:
    """The validations of a run (all its stages, and the runs it was ``--init`` from: ``lineage_records``), each
    with the metrics whose names start with ``prefix`` and the training seconds before it (``elapsed`` restarts at
    0 on a resume: a resumed run counts what it trained, not the time it was stopped)."""
    points: list[CurvePoint] = []
    seconds = 0.0
    for _, rec in lineage_records(run):
        elapsed = rec.get("elapsed")
        if isinstance(elapsed, int | float) and math.isfinite(elapsed):
            seconds = float(elapsed)
        values = {k: float(v) for k, v in rec.items() if k.startswith(prefix) and isinstance(v, int | float)}
        if values:
            points.append(CurvePoint(rec["iter"], seconds, values))
    return points


def plateau(curve: list[CurvePoint], keys: tuple[str, ...], patience: int, source: str = "<curve>") -> Plateau:
    """The best point of ``curve`` by ``keys`` (the first one that reached it, as ``best/`` keeps), and whether
    ``patience`` validations followed without beating it: the trainer's stopping rule, applied after the fact.
    ``source``: the run the curve is of, named when it logged no validation of ``keys``."""
    scored = [p for p in curve if all(k in p.values for k in keys)]
    if not scored:
        raise DataError(source, f"no validation logged {', '.join(keys)}")
    best = 0
    for i, p in enumerate(scored):
        if [p.values[k] for k in keys] > [scored[best].values[k] for k in keys]:
            best = i
    after = len(scored) - 1 - best
    b = scored[best]
    return Plateau(b.iter, b.seconds, b.values, after >= patience, after)
