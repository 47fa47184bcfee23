"""Readers for R2R/R4R, REVERIE, RxR (guide JSONL, English) and SOON (JSONL) into one Episode record.

instr_id conventions: R2R ``<path_id>_<k>``, REVERIE ``<path_id>_<objId>_<k>``, RxR the
``instruction_id``, SOON ``<path_id>_<k>``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from ..errors import DataError
from ..paths import read_json
from .graph import GraphStore

DATASETS = ("r2r", "r4r", "reverie", "soon", "rxr")


@dataclass
class Episode:
    """One instruction-following episode.

    ``path`` is the reference route (start first; only the start for unreleased test splits),
    ``goals`` the viewpoints that count as success (R2R: the path's end; REVERIE/SOON: the
    viewpoints from which the target object is seen), ``heading`` the start heading in radians.
    """

    instr_id: str
    dataset: str
    scan: str
    path: list[str]
    heading: float
    instruction: str
    goals: list[str] = field(default_factory=list)
    path_id: str = ""
    distance: float | None = None
    obj_id: str | None = None
    token_ids: list[int] | None = None
    extras: dict = field(default_factory=dict)

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def has_goal(self) -> bool:
        return bool(self.goals)


def read_jsonl(path: Path) -> list:
    out = []
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    for n, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise DataError(path, f"malformed JSON: {exc}", record=f"line {n}") from None
            except RecursionError:
                raise DataError(path, "JSON nested too deeply to read", record=f"line {n}") from None
    return out


def _need(rec: dict, keys: Iterable[str], path: Path, name: str):
    if not isinstance(rec, dict):
        raise DataError(path, "record is not an object", record=name)
    missing = [k for k in keys if k not in rec]
    if missing:
        raise DataError(path, f"missing field(s) {', '.join(missing)}", record=name)


def parse_r2r(records: list, path: Path, dataset: str = "r2r") -> list[Episode]:
    episodes = []
    for n, rec in enumerate(records):
        name = f"path_id {rec.get('path_id', '?')}" if isinstance(rec, dict) else f"#{n}"
        _need(rec, ("scan", "path_id", "path", "heading", "instructions"), path, name)
        vps = [str(v) for v in rec["path"]]
        if not vps:
            raise DataError(path, "empty path", record=name)
        for k, text in enumerate(rec["instructions"]):
            episodes.append(Episode(
                instr_id=f"{rec['path_id']}_{k}", dataset=dataset, scan=rec["scan"], path=vps,
                heading=float(rec["heading"]), instruction=str(text), path_id=str(rec["path_id"]),
                goals=[vps[-1]] if len(vps) > 1 or rec.get("distance") is not None else [],
                distance=float(rec["distance"]) if rec.get("distance") is not None else None,
            ))
    return episodes


def parse_reverie(records: list, path: Path, object_viewpoints: Callable[[str, str], list[str]] | None = None
                  ) -> list[Episode]:
    """REVERIE episodes; ``object_viewpoints(scan, obj_id)`` gives the goal set (else the path's end)."""
    episodes = []
    for n, rec in enumerate(records):
        name = f"id {rec.get('id', rec.get('path_id', '?'))}" if isinstance(rec, dict) else f"#{n}"
        _need(rec, ("scan", "path", "heading", "instructions"), path, name)
        vps = [str(v) for v in rec["path"]]
        if not vps:
            raise DataError(path, "empty path", record=name)
        obj = str(rec["objId"]) if rec.get("objId") is not None else None
        path_id = str(rec.get("path_id", str(rec.get("id", n)).split("_")[0]))
        base = f"{path_id}_{obj}" if obj is not None else str(rec.get("id", path_id))
        goals: list[str] = []
        if obj is not None and len(vps) > 1:
            goals = list(object_viewpoints(rec["scan"], obj)) if object_viewpoints else []
            if vps[-1] not in goals:
                goals.append(vps[-1])
        for k, text in enumerate(rec["instructions"]):
            episodes.append(Episode(
                instr_id=f"{base}_{k}", dataset="reverie", scan=rec["scan"], path=vps,
                heading=float(rec["heading"]), instruction=str(text), path_id=path_id, goals=goals,
                distance=float(rec["distance"]) if rec.get("distance") is not None else None, obj_id=obj,
            ))
    return episodes


def parse_rxr(records: list, path: Path, languages=("en-US", "en-IN")) -> list[Episode]:
    episodes = []
    for n, rec in enumerate(records):
        name = f"instruction_id {rec.get('instruction_id', '?')}" if isinstance(rec, dict) else f"line {n + 1}"
        _need(rec, ("instruction_id", "scan", "path", "heading", "instruction", "language"), path, name)
        if not str(rec["language"]).startswith("en") or (languages and rec["language"] not in languages):
            continue
        vps = [str(v) for v in rec["path"]]
        if not vps:
            raise DataError(path, "empty path", record=name)
        episodes.append(Episode(
            instr_id=str(rec["instruction_id"]), dataset="rxr", scan=rec["scan"], path=vps,
            heading=float(rec["heading"]), instruction=str(rec["instruction"]),
            path_id=str(rec.get("path_id", "")), goals=[vps[-1]],
            extras={"language": rec["language"]},
        ))
    return episodes


def parse_soon(records: list, path: Path, instr_type: str = "full") -> list[Episode]:
    """SOON JSONL: ``instructions[k]`` are dicts keyed by type; goals are the bboxes' image_ids."""
    episodes = []
    for n, rec in enumerate(records):
        name = f"path_id {rec.get('path_id', '?')}" if isinstance(rec, dict) else f"line {n + 1}"
        _need(rec, ("scan", "path_id", "path", "instructions", "bboxes"), path, name)
        vps = [str(v) for v in rec["path"]]
        if not vps:
            raise DataError(path, "empty path", record=name)
        goals, objs = [], {}
        for box in rec["bboxes"]:
            if not isinstance(box, dict) or "image_id" not in box:
                raise DataError(path, "bbox without image_id", record=name)
            goals.append(str(box["image_id"]))
            label = box.get("pseudo_label") or {}
            if "obj_id" in label:
                objs[str(box["image_id"])] = str(label["obj_id"])
        for k, instr in enumerate(rec["instructions"]):
            text = instr.get(instr_type) if isinstance(instr, dict) else instr
            if not isinstance(text, str):
                raise DataError(path, f"instruction {k} has no '{instr_type}' text", record=name)
            episodes.append(Episode(
                instr_id=f"{rec['path_id']}_{k}", dataset="soon", scan=rec["scan"], path=vps,
                heading=float(rec.get("heading", 1.52)), instruction=text, path_id=str(rec["path_id"]),
                goals=goals, obj_id=next(iter(objs.values()), None),
                extras={"goal_objects": objs},
            ))
    return episodes


def annotation_file(data_root: str | os.PathLike, dataset: str, split: str) -> Path:
    root = Path(data_root)
    return {
        "r2r": root / "R2R" / f"R2R_{split}.json",
        "r4r": root / "R4R" / f"R4R_{split}.json",
        "reverie": root / "REVERIE" / f"REVERIE_{split}.json",
        "rxr": root / "RxR" / f"rxr_{split}_guide.jsonl",
        "soon": root / "SOON" / f"{split}.jsonl",
    }[dataset]


def validate_episodes(episodes: list[Episode], graphs: GraphStore, path: Path, strict: bool = True
                      ) -> tuple[list[Episode], int]:
    """Check scans, viewpoints and reachability; raise (strict) or drop and count bad episodes."""
    good, skipped = [], 0
    for ep in episodes:
        try:
            if not graphs.has_scan(ep.scan):
                raise DataError(path, f"unknown scan {ep.scan}", record=ep.instr_id)
            graph = graphs[ep.scan]
            for vp in ep.path + ep.goals:
                if vp not in graph:
                    raise DataError(path, f"viewpoint {vp} is not in scan {ep.scan}", record=ep.instr_id)
            for a, b in zip(ep.path, ep.path[1:]):
                if a != b and not graph.is_edge(a, b):
                    raise DataError(path, f"path jumps between non-adjacent {a} and {b}", record=ep.instr_id)
            if ep.goals and not any(graph.distance(ep.start, g) < float("inf") for g in ep.goals):
                raise DataError(path, "goal is unreachable from the start", record=ep.instr_id)
        except DataError:
            if strict:
                raise
            skipped += 1
            continue
        good.append(ep)
    return good, skipped


def load_episodes(data_root: str | os.PathLike, dataset: str, split: str, graphs: GraphStore | None = None,
                  strict: bool = True, report: Callable[[str], None] | None = None) -> list[Episode]:
    """Episodes of one split, validated against the root's graphs.

    ``strict=False`` drops invalid records and reports their count through ``report``.
    """
    if dataset not in DATASETS:
        raise DataError(data_root, f"unknown dataset {dataset!r}; choose from {', '.join(DATASETS)}")
    path = annotation_file(data_root, dataset, split)
    graphs = graphs or GraphStore(data_root)
    if dataset in ("r2r", "r4r"):
        records, parse = read_json(path), lambda recs: parse_r2r(recs, path, dataset)
    elif dataset == "reverie":
        from .objects import BBoxIndex  # the REVERIE goal sets need the per-view boxes

        boxes = BBoxIndex(data_root)
        records, parse = read_json(path), lambda recs: parse_reverie(recs, path, boxes.object_viewpoints)
    elif dataset == "rxr":
        records, parse = read_jsonl(path), lambda recs: parse_rxr(recs, path)
    else:
        records, parse = read_jsonl(path), lambda recs: parse_soon(recs, path)
    if not isinstance(records, list):
        raise DataError(path, "expected a list of records")
    if strict:
        episodes, bad = parse(records), 0
    else:
        episodes, bad = [], 0
        for rec in records:
            try:
                episodes.extend(parse([rec]))
            except DataError:
                bad += 1
    episodes, skipped = validate_episodes(episodes, graphs, path, strict)
    skipped += bad
    if skipped and report is not None:
        report(f"{path}: skipped {skipped} invalid episode(s)")
    return episodes


def available_splits(data_root: str | os.PathLike, dataset: str) -> list[str]:
    template = annotation_file(data_root, dataset, "SPLIT")
    prefix, suffix = template.name.split("SPLIT")
    return sorted(p.name[len(prefix): len(p.name) - len(suffix)] for p in template.parent.glob(f"{prefix}*{suffix}"))
