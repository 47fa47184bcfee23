"""Score a submission file against a split's episodes.

Prediction files are read in every form the field writes (``parse_predictions``)::

    [{"instr_id": "4332_0", "trajectory": [[viewpoint, heading, elevation], ...]}]       the simulator's (R2R, RxR)
    ... "trajectory": [[viewpoint], ...]  or  [[vp], [vp, vp], ...]                        GOAT's steps, DUET's segments
    ... "predObjId": 215  /  "pred_objid": "215"                                          REVERIE (leaderboard / DUET)
    ... "trajectory": {"path": [...], "obj_heading": [h], "obj_elevation": [e]}           SOON's release

and written in the leaderboard form (``submission_record``). Unlike DUET, which scores whatever it gets, a
submission must cover the split exactly (or, with ``only_present``, a subset of it), start at each episode's start and
move along graph edges. A REVERIE/SOON record without an object prediction is scored as a grounding miss and counted
in the result's ``warnings``; one with an object prediction of the wrong type is refused.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from ..data.annotations import Episode
from ..data.graph import GraphStore, ScanGraph
from ..errors import ConfigError, DataError
from ..paths import atomic_write_text, read_json
from .metrics import DEFAULT_PROTOCOL, outcome, score_episode, summarize, summarize_outcomes


@dataclass(frozen=True)
class Prediction:
    """One submitted trajectory: ``(viewpoint, heading, elevation)`` steps (angles None where the file has none),
    the predicted object id (REVERIE) or direction ``(heading, elevation)`` (SOON), from file ``source``."""

    instr_id: str
    trajectory: tuple[tuple[str, float | None, float | None], ...]
    pred_objid: str | None
    source: str
    obj_direction: tuple[float, float] | None = None

    @property
    def viewpoints(self) -> list[str]:
        return [step[0] for step in self.trajectory]


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _steps(traj, source: str, instr_id: str) -> tuple[tuple[str, float | None, float | None], ...]:
    """``[vp, h, e]`` steps, ``[vp]`` steps, DUET's ``[vp, vp, ...]`` segments or bare viewpoint ids, flattened."""
    if not isinstance(traj, list) or not traj:
        raise DataError(source, "trajectory must be a non-empty list", record=instr_id)
    steps: list[tuple[str, float | None, float | None]] = []
    for k, step in enumerate(traj):
        if isinstance(step, str):
            steps.append((step, None, None))
        elif (
            isinstance(step, (list, tuple))
            and len(step) == 3
            and isinstance(step[0], str)
            and not isinstance(step[1], str)
        ):
            if not (_number(step[1]) and _number(step[2])):
                raise DataError(
                    source,
                    f"trajectory step {k} is not [viewpoint, heading, elevation] with finite angles: {step!r}",
                    record=instr_id,
                )
            steps.append((step[0], float(step[1]), float(step[2])))
        elif isinstance(step, (list, tuple)) and step and all(isinstance(vp, str) for vp in step):
            if len(step) == 3 and all(_numeric_text(x) for x in step[1:]):
                raise DataError(
                    source,
                    f"trajectory step {k}: heading and elevation must be numbers, not strings: {step!r}",
                    record=instr_id,
                )
            steps.extend((vp, None, None) for vp in step)
        else:
            raise DataError(
                source,
                f"trajectory step {k} is not [viewpoint, heading, elevation], nor [viewpoint, ...]: {step!r}",
                record=instr_id,
            )
    return tuple(steps)


def _numeric_text(text: str) -> bool:
    """Whether a string reads as a number ("4.75"): an angle written as text, not a viewpoint id."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def _object_id(rec: dict, source: str, instr_id: str) -> str | None:
    """The object prediction under ``predObjId`` (leaderboard) or ``pred_objid`` (DUET, qad): an int or a string;
    None when absent or null. Another type, or two keys that disagree, is refused."""
    found = {}
    for key in ("predObjId", "pred_objid"):
        value = rec.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise DataError(source, f"{key} must be an integer or a string object id, got {value!r}", record=instr_id)
        found[key] = str(value)
    if len(set(found.values())) > 1:
        raise DataError(
            source, f"predObjId {found['predObjId']} and pred_objid {found['pred_objid']} disagree", record=instr_id
        )
    return next(iter(found.values()), None)


def _angle_value(value, key: str, source: str, instr_id: str) -> float:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    if not _number(value):
        raise DataError(
            source, f"{key} must be a finite number (or a one-element list of one), got {value!r}", record=instr_id
        )
    return float(value)


def _parse_entry(rec, n: int, source: str) -> Prediction:
    if not isinstance(rec, dict):
        raise DataError(source, "entry is not an object", record=f"#{n}")
    instr_id = rec.get("instr_id")
    if isinstance(instr_id, bool) or not isinstance(instr_id, (str, int)):
        raise DataError(source, "entry has no string instr_id", record=f"#{n}")
    instr_id = str(instr_id)
    traj = rec.get("trajectory")
    direction_from = rec
    if isinstance(traj, dict):  # SOON's release: {"path": steps, "obj_heading": [h], "obj_elevation": [e]}
        direction_from, traj = traj, traj.get("path")
    direction = None
    present = [k for k in ("obj_heading", "obj_elevation") if direction_from.get(k) not in (None, [])]
    if len(present) == 1:
        raise DataError(source, f"{present[0]} is given without its partner", record=instr_id)
    if present:
        direction = (
            _angle_value(direction_from["obj_heading"], "obj_heading", source, instr_id),
            _angle_value(direction_from["obj_elevation"], "obj_elevation", source, instr_id),
        )
    return Prediction(instr_id, _steps(traj, source, instr_id), _object_id(rec, source, instr_id), source, direction)


def submission_record(record: dict, dataset: str) -> dict:
    """A prediction in its leaderboard form: REVERIE adds ``predObjId`` (an int where the id is numeric) beside
    ``pred_objid``; SOON nests the trajectory as ``{"path", "obj_heading": [h], "obj_elevation": [e]}``."""
    out = {k: v for k, v in record.items() if k not in ("obj_heading", "obj_elevation")}
    if dataset == "reverie":
        objid = record.get("pred_objid")
        out["predObjId"] = int(objid) if isinstance(objid, str) and objid.isdigit() else objid
    elif dataset == "soon" and isinstance(record.get("trajectory"), list):
        h, e = record.get("obj_heading"), record.get("obj_elevation")
        out["trajectory"] = {
            "path": record["trajectory"],
            "obj_heading": [h] if h is not None else [],
            "obj_elevation": [e] if e is not None else [],
        }
    return out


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
    predictions = parse_predictions(read_json(path, missing="predictions file not found"), str(path))
    if not predictions:
        raise DataError(path, "holds no predictions (an empty list)")
    return predictions


def write_predictions(path: str | os.PathLike, records: Iterable[dict], dataset: str | None = None) -> None:
    """Write submission records atomically, in ``dataset``'s leaderboard form (``submission_record``), after
    checking them with ``parse_predictions``."""
    records = [submission_record(r, dataset) for r in records] if dataset else list(records)
    parse_predictions(records, str(path))
    atomic_write_text(path, json.dumps(records))


def check_trajectory(graph: ScanGraph, episode: Episode, pred: Prediction) -> None:
    """DataError unless the trajectory starts at the start, stays in the scan and follows edges."""
    vps = pred.viewpoints
    for vp in vps:
        if vp not in graph:
            raise DataError(pred.source, f"viewpoint {vp} is not in scan {graph.scan}", record=pred.instr_id)
    if vps[0] != episode.start:
        raise DataError(
            pred.source,
            f"trajectory starts at {vps[0]}, not at the episode start {episode.start}",
            record=pred.instr_id,
        )
    for a, b in zip(vps, vps[1:]):
        if a != b and not graph.is_edge(a, b):
            raise DataError(pred.source, f"trajectory jumps between non-adjacent {a} and {b}", record=pred.instr_id)


def evaluate(
    graphs: Mapping[str, ScanGraph] | GraphStore,
    episodes: list[Episode],
    predictions: Mapping[str, Prediction] | str | os.PathLike,
    only_present: bool = False,
    protocol: str = DEFAULT_PROTOCOL,
) -> dict:
    """Score predictions under ``protocol`` (``metrics.PROTOCOLS``): ``{"summary": {...}, "outcomes": {...},
    "per_episode": [{"instr_id", metrics..., "outcome", "followed", "departure"}], "warnings": [...]}``.

    ``graphs`` is a GraphStore or ``{scan: ScanGraph}``; ``predictions`` a ``load_predictions`` result or a file
    path. Every episode needs a prediction unless ``only_present``. ``warnings`` are lines for the user (records
    scored as grounding misses for want of an object prediction); the command line prints them.
    """
    if not isinstance(predictions, Mapping):
        predictions = load_predictions(predictions)
    source = next(iter(predictions.values())).source if predictions else "<predictions>"
    goalless = [ep for ep in episodes if not ep.has_goal]
    if goalless and len(goalless) == len(episodes):
        raise ConfigError(
            f"{len(goalless)} episode(s), e.g. {goalless[0].instr_id}, have no goal: a test split, "
            "whose goals are unreleased, cannot be evaluated locally"
        )
    if goalless:
        raise ConfigError(
            f"{len(goalless)} of the split's {len(episodes)} episodes have no goal, e.g. {goalless[0].instr_id} "
            "(its path is only a start): fix or remove that record of the annotation file"
        )
    by_id = {ep.instr_id: ep for ep in episodes}
    unknown = [i for i in predictions if i not in by_id]
    if unknown:
        raise DataError(source, f"instr_id is not an episode of this split ({len(unknown)} such)", record=unknown[0])
    scored = [ep for ep in episodes if ep.instr_id in predictions] if only_present else list(episodes)
    if not scored:
        raise DataError(source, "no predictions to evaluate")
    missing = [ep.instr_id for ep in scored if ep.instr_id not in predictions]
    if missing:
        raise DataError(
            source,
            f"no prediction for {len(missing)} episode(s) of the split (pass --only-present to score a subset)",
            record=missing[0],
        )
    unboxed = [ep for ep in scored if ep.dataset == "soon" and not ep.extras.get("goal_boxes")]
    if unboxed:
        raise DataError(
            source,
            f"{len(unboxed)} SOON episode(s) have no target box corners (bboxes[].target."
            "left_top ...) in their annotation: grounding cannot be scored",
            record=unboxed[0].instr_id,
        )
    per_episode, no_object = [], []
    for ep in scored:
        pred = predictions[ep.instr_id]
        graph = graphs[ep.scan]
        check_trajectory(graph, ep, pred)
        if (ep.dataset == "reverie" and pred.pred_objid is None) or (
            ep.dataset == "soon" and pred.obj_direction is None
        ):
            no_object.append(ep.instr_id)
        scores = score_episode(graph, ep, pred.viewpoints, pred.pred_objid, pred.obj_direction, protocol)
        per_episode.append({"instr_id": ep.instr_id, **scores, **outcome(graph, ep, pred.viewpoints, scores)})
    warnings = []
    if no_object:
        what = "predObjId / pred_objid" if scored[0].dataset == "reverie" else "obj_heading / obj_elevation"
        warnings.append(
            f"{source}: {len(no_object)} of {len(scored)} records (e.g. {no_object[0]}) have no object "
            f"prediction ({what}): their RGS and RGSPL count as misses"
        )
    summary = summarize(per_episode, protocol)
    if scored[0].dataset in ("reverie", "soon"):
        summary["no_object_prediction"] = len(no_object)
    return {
        "summary": summary,
        "outcomes": summarize_outcomes(per_episode, [len(ep.path) for ep in scored]),
        "per_episode": per_episode,
        "warnings": warnings,
    }
