"""Score a submission file against a split's episodes.

Submission format (the Matterport3D simulator's, plus REVERIE's ``pred_objid``)::

    [{"instr_id": "4332_0", "trajectory": [[viewpoint, heading, elevation], ...], "pred_objid": 215}]

Unlike DUET, which scores whatever it gets, a submission must cover the split exactly (or, with
``only_present``, a subset of it), start at each episode's start and move along graph edges.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from ..data.annotations import Episode
from ..data.graph import ScanGraph
from ..errors import ConfigError, DataError
from ..paths import atomic_write_text, read_json
from .metrics import outcome, score_episode, summarize, summarize_outcomes


@dataclass(frozen=True)
class Prediction:
    """One submitted trajectory: ``(viewpoint, heading, elevation)`` steps, from file ``source``."""

    instr_id: str
    trajectory: tuple[tuple[str, float, float], ...]
    pred_objid: str | None
    source: str

    @property
    def viewpoints(self) -> list[str]:
        return [step[0] for step in self.trajectory]


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _parse_entry(rec, n: int, source: str) -> Prediction:
    if not isinstance(rec, dict):
        raise DataError(source, "entry is not an object", record=f"#{n}")
    instr_id = rec.get("instr_id")
    if isinstance(instr_id, bool) or not isinstance(instr_id, (str, int)):
        raise DataError(source, "entry has no string instr_id", record=f"#{n}")
    instr_id = str(instr_id)
    traj = rec.get("trajectory")
    if not isinstance(traj, list) or not traj:
        raise DataError(source, "trajectory must be a non-empty list", record=instr_id)
    steps = []
    for k, step in enumerate(traj):
        if not (isinstance(step, (list, tuple)) and len(step) == 3 and isinstance(step[0], str)
                and _number(step[1]) and _number(step[2])):
            raise DataError(source, f"trajectory step {k} is not [viewpoint, heading, elevation]: {step!r}",
                            record=instr_id)
        steps.append((step[0], float(step[1]), float(step[2])))
    objid = rec.get("pred_objid")
    return Prediction(instr_id, tuple(steps), None if objid is None else str(objid), source)


def parse_predictions(records, source: str = "<predictions>") -> dict[str, Prediction]:
    """Check submission records and index them by instr_id (duplicates are an error)."""
    if not isinstance(records, list):
        raise DataError(source, "expected a JSON list of {instr_id, trajectory} entries")
    out: dict[str, Prediction] = {}
    for n, rec in enumerate(records):
        pred = _parse_entry(rec, n, source)
        if pred.instr_id in out:
            raise DataError(source, "duplicate instr_id", record=pred.instr_id)
        out[pred.instr_id] = pred
    return out


def load_predictions(path: str | os.PathLike) -> dict[str, Prediction]:
    """Read a submission file: ``{instr_id: Prediction}``."""
    path = Path(path)
    return parse_predictions(read_json(path, missing="predictions file not found"), str(path))


def write_predictions(path: str | os.PathLike, records: Iterable[dict]) -> None:
    """Write submission records atomically (after checking them with ``parse_predictions``)."""
    records = list(records)
    parse_predictions(records, str(path))
    atomic_write_text(path, json.dumps(records))


def check_trajectory(graph: ScanGraph, episode: Episode, pred: Prediction) -> None:
    """DataError unless the trajectory starts at the start, stays in the scan and follows edges."""
    vps = pred.viewpoints
    for vp in vps:
        if vp not in graph:
            raise DataError(pred.source, f"viewpoint {vp} is not in scan {graph.scan}", record=pred.instr_id)
    if vps[0] != episode.start:
        raise DataError(pred.source, f"trajectory starts at {vps[0]}, not at the episode start {episode.start}",
                        record=pred.instr_id)
    for a, b in zip(vps, vps[1:]):
        if a != b and not graph.is_edge(a, b):
            raise DataError(pred.source, f"trajectory jumps between non-adjacent {a} and {b}",
                            record=pred.instr_id)


def evaluate(graphs: Mapping[str, ScanGraph], episodes: list[Episode],
             predictions: Mapping[str, Prediction] | str | os.PathLike, only_present: bool = False) -> dict:
    """Score predictions: ``{"summary": {...}, "outcomes": {...}, "per_episode": [{"instr_id", metrics...,
    "outcome", "followed", "departure"}]}`` (``metrics.outcome``).

    ``graphs`` is a GraphStore or ``{scan: ScanGraph}``; ``predictions`` a ``load_predictions``
    result or a file path. Every episode needs a prediction unless ``only_present``.
    """
    if not isinstance(predictions, Mapping):
        predictions = load_predictions(predictions)
    source = next(iter(predictions.values())).source if predictions else "<predictions>"
    goalless = [ep for ep in episodes if not ep.has_goal]
    if goalless:
        raise ConfigError(f"{len(goalless)} episode(s), e.g. {goalless[0].instr_id}, have no goal: a test split, "
                          "whose goals are unreleased, cannot be evaluated locally")
    by_id = {ep.instr_id: ep for ep in episodes}
    unknown = [i for i in predictions if i not in by_id]
    if unknown:
        raise DataError(source, f"instr_id is not an episode of this split ({len(unknown)} such)", record=unknown[0])
    scored = [ep for ep in episodes if ep.instr_id in predictions] if only_present else list(episodes)
    if not scored:
        raise DataError(source, "no predictions to evaluate")
    missing = [ep.instr_id for ep in scored if ep.instr_id not in predictions]
    if missing:
        raise DataError(source, f"no prediction for {len(missing)} episode(s) of the split (pass --only-present "
                        "to score a subset)", record=missing[0])
    per_episode = []
    for ep in scored:
        pred = predictions[ep.instr_id]
        graph = graphs[ep.scan]
        check_trajectory(graph, ep, pred)
        scores = score_episode(graph, ep, pred.viewpoints, pred.pred_objid)
        per_episode.append({"instr_id": ep.instr_id, **scores, **outcome(graph, ep, pred.viewpoints, scores)})
    return {"summary": summarize(per_episode),
            "outcomes": summarize_outcomes(per_episode, [len(ep.path) for ep in scored]),
            "per_episode": per_episode}
