"""Readers for R2R/R4R, REVERIE, RxR (guide JSONL, English) and SOON (JSONL) into one Episode record.

instr_id conventions: R2R ``<path_id>_<k>``, REVERIE ``<path_id>_<objId>_<k>``, RxR the
``instruction_id``, SOON ``<path_id>_<k>``.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from ..errors import DataError
from ..paths import loads_json, read_input_text, read_json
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
        lines = read_input_text(path).splitlines()
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except IsADirectoryError:
        raise DataError(path, "is a directory, not a JSON lines file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, f"cannot read: {exc}") from None
    for n, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(loads_json(line))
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


def _text(rec: dict, key: str, path: Path, name: str) -> str:
    value = rec[key]
    if not isinstance(value, (str, int)) or isinstance(value, bool):
        raise DataError(path, f"field {key} must be a string or an integer, got {value!r}", record=name)
    return str(value)


HEADING_LIMIT = 2 * math.pi + 0.01  # a start heading beyond a turn either way is not radians


def _angle(rec: dict, key: str, path: Path, name: str, default: float | None = None) -> float:
    value = rec.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DataError(path, f"field {key} must be a finite number (radians), got {value!r}", record=name)
    if key == "heading" and abs(value) > HEADING_LIMIT:  # every release's headings lie in [0, 2 pi)
        raise DataError(path, f"field heading {value!r} is not an angle in radians (degrees?)", record=name)
    return float(value)


def _viewpoints(rec: dict, path: Path, name: str) -> list[str]:
    vps = rec["path"]
    if not isinstance(vps, list) or not vps or not all(isinstance(v, str) for v in vps):
        raise DataError(path, "field path must be a non-empty list of viewpoint ids", record=name)
    return list(vps)


def _texts(rec: dict, path: Path, name: str) -> list:
    texts = rec["instructions"]
    if not isinstance(texts, list):
        raise DataError(path, f"field instructions must be a list, got {type(texts).__name__}", record=name)
    if not texts:  # the record would give no episode, and drop out of every count without a word
        raise DataError(path, "field instructions is an empty list: the record gives no episode", record=name)
    return texts


def _instruction(text, k: int, path: Path, name: str) -> str:
    if not isinstance(text, str):
        raise DataError(path, f"instruction {k} must be a string, got {type(text).__name__}", record=name)
    if not text.strip():  # an episode of no words: a model would be trained or scored on following nothing
        raise DataError(path, f"instruction {k} is empty: the record gives no instruction to follow", record=name)
    return text


def _distance(rec: dict, path: Path, name: str) -> float | None:
    if rec.get("distance") is None:
        return None
    value = rec["distance"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise DataError(path, f"field distance must be a finite number of metres >= 0, got {value!r}", record=name)
    return float(value)


def parse_r2r(records: list, path: Path, dataset: str = "r2r") -> list[Episode]:
    """R2R/R4R records (also the ``_enc`` files: their ``instr_encodings`` are not read, qad tokenizes itself)."""
    episodes = []
    for n, rec in enumerate(records):
        name = f"path_id {rec.get('path_id', '?')}" if isinstance(rec, dict) else f"#{n}"
        _need(rec, ("scan", "path_id", "path", "heading", "instructions"), path, name)
        vps, path_id, distance = (
            _viewpoints(rec, path, name),
            _text(rec, "path_id", path, name),
            _distance(rec, path, name),
        )
        scan, heading = _text(rec, "scan", path, name), _angle(rec, "heading", path, name)
        for k, text in enumerate(_texts(rec, path, name)):
            episodes.append(
                Episode(
                    instr_id=f"{path_id}_{k}",
                    dataset=dataset,
                    scan=scan,
                    path=vps,
                    heading=heading,
                    instruction=_instruction(text, k, path, name),
                    path_id=path_id,
                    goals=[vps[-1]] if len(vps) > 1 or distance is not None else [],
                    distance=distance,
                )
            )
    return episodes


def parse_reverie(
    records: list, path: Path, object_viewpoints: Callable[[str, str], list[str]] | None = None
) -> list[Episode]:
    """REVERIE episodes; ``object_viewpoints(scan, obj_id)`` gives the goal set: the viewpoints from which the object
    is boxed (the release's success rule; the path's end is not added when it does not see the object)."""
    episodes = []
    for n, rec in enumerate(records):
        name = f"id {rec.get('id', rec.get('path_id', '?'))}" if isinstance(rec, dict) else f"#{n}"
        _need(rec, ("scan", "path", "heading", "instructions"), path, name)
        vps, scan, heading = (
            _viewpoints(rec, path, name),
            _text(rec, "scan", path, name),
            _angle(rec, "heading", path, name),
        )
        obj = _text(rec, "objId", path, name) if rec.get("objId") is not None else None
        path_id = _text(rec, "path_id", path, name) if "path_id" in rec else str(rec.get("id", n)).split("_")[0]
        base = str(rec["id"]) if "id" in rec and obj is None else f"{path_id}_{obj}" if obj is not None else path_id
        goals: list[str] = []
        if obj is not None and len(vps) > 1:
            if object_viewpoints is None:
                raise DataError(path, "REVERIE goal sets need the object boxes", record=name)
            goals = list(object_viewpoints(scan, obj))
            if not goals:
                raise DataError(
                    path, f"object {obj} is boxed from no viewpoint of scan {scan}: no goal to score", record=name
                )
        for k, text in enumerate(_texts(rec, path, name)):
            episodes.append(
                Episode(
                    instr_id=f"{base}_{k}",
                    dataset="reverie",
                    scan=scan,
                    path=vps,
                    heading=heading,
                    instruction=_instruction(text, k, path, name),
                    path_id=path_id,
                    goals=goals,
                    distance=_distance(rec, path, name),
                    obj_id=obj,
                )
            )
    return episodes


def language_code(text: str) -> str:
    """A language tag as RxR writes it (``en-US``), whatever its case and separator (``EN_us``)."""
    parts = text.strip().replace("_", "-").split("-")
    return "-".join([parts[0].lower(), *(p.upper() for p in parts[1:])])


def parse_rxr(records: list, path: Path, languages=("en-US", "en-IN")) -> list[Episode]:
    """RxR's records of ``languages`` (tags matched whatever their case and separator: ``EN_us`` is ``en-US``); the
    records of other languages are left out with a note on stderr that counts them per language."""
    episodes = []
    wanted = {language_code(code) for code in languages}
    left_out: dict[str, int] = {}
    for n, rec in enumerate(records):
        name = f"instruction_id {rec.get('instruction_id', '?')}" if isinstance(rec, dict) else f"line {n + 1}"
        _need(rec, ("instruction_id", "scan", "path", "heading", "instruction", "language"), path, name)
        language = language_code(_text(rec, "language", path, name))
        if not language.startswith("en") or (wanted and language not in wanted):
            left_out[language] = left_out.get(language, 0) + 1
            continue
        vps = _viewpoints(rec, path, name)
        episodes.append(
            Episode(
                instr_id=_text(rec, "instruction_id", path, name),
                dataset="rxr",
                scan=_text(rec, "scan", path, name),
                path=vps,
                heading=_angle(rec, "heading", path, name),
                instruction=_instruction(rec["instruction"], 0, path, name),
                path_id=str(rec.get("path_id", "")),
                goals=[vps[-1]],
                extras={"language": language},
            )
        )
    if left_out:
        counts = ", ".join(f"{code} {k}" for code, k in sorted(left_out.items()))
        print(
            f"qad: note: {path}: {len(episodes)} records in {', '.join(sorted(wanted))} read, "
            f"{sum(left_out.values())} of other languages left out ({counts})",
            file=sys.stderr,
        )
    return episodes


SOON_CORNERS = ("left_top", "right_top", "right_bottom", "left_bottom")


def _soon_box(box, k: int, path: Path, name: str) -> tuple[str, tuple[tuple[float, float], ...], str | None]:
    """One SOON bbox: its viewpoint, the target's corner polygon ``((heading, elevation) x 4)`` and its pseudo-label
    object id. The corners are required: the release scores grounding by them (its evaluator fails without them)."""
    where = f"{name}, bboxes[{k}]"
    if not isinstance(box, dict) or not isinstance(box.get("image_id"), str):
        raise DataError(path, "bbox without a string image_id", record=where)
    target = box.get("target")
    if not isinstance(target, dict) or not all(c in target for c in SOON_CORNERS):
        raise DataError(
            path,
            f"bbox has no target corners ({', '.join(SOON_CORNERS)}): SOON grounding is scored by them",
            record=where,
        )
    try:
        raw = [(target[c]["heading"], target[c]["elevation"]) for c in SOON_CORNERS]
    except (KeyError, TypeError):
        raise DataError(path, "target corners must carry numeric heading and elevation", record=where) from None
    for corner, pair in zip(SOON_CORNERS, raw):  # "0.2" or true is no angle: never read as 0.2 or 1.0 radians
        for what, v in zip(("heading", "elevation"), pair):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise DataError(
                    path, f"target corner {corner} {what} must be a number (radians), got {v!r}", record=where
                )
    polygon = tuple((float(h), float(e)) for h, e in raw)
    if not all(math.isfinite(v) for corner in polygon for v in corner):
        raise DataError(path, "target corners must be finite", record=where)
    label = box.get("pseudo_label")
    if label is not None and not isinstance(label, dict):
        raise DataError(path, f"pseudo_label must be an object with obj_id, not {type(label).__name__}", record=where)
    obj = str(label["obj_id"]) if label and label.get("obj_id") is not None else None
    return box["image_id"], polygon, obj


def parse_soon(records: list, path: Path, instr_type: str = "full") -> list[Episode]:
    """SOON JSONL: ``instructions[k]`` are dicts keyed by type; goals are the bboxes' image_ids, and
    ``extras["goal_boxes"]`` maps each to its target polygon (for grounding, as the release scores it)."""
    episodes = []
    for n, rec in enumerate(records):
        name = f"path_id {rec.get('path_id', '?')}" if isinstance(rec, dict) else f"line {n + 1}"
        _need(rec, ("scan", "path_id", "path", "instructions", "bboxes"), path, name)
        vps, path_id = _viewpoints(rec, path, name), _text(rec, "path_id", path, name)
        if not isinstance(rec["bboxes"], list):
            raise DataError(path, "field bboxes must be a list", record=name)
        goals: list = []
        boxes: dict = {}
        objs: dict = {}
        for k, box in enumerate(rec["bboxes"]):
            vp, polygon, obj = _soon_box(box, k, path, name)
            if vp not in boxes:  # the release scores the first box of a viewpoint
                goals.append(vp)
                boxes[vp] = polygon
            if obj is not None:
                objs.setdefault(vp, obj)
        for k, instr in enumerate(_texts(rec, path, name)):
            text = instr.get(instr_type) if isinstance(instr, dict) else instr
            if not isinstance(text, str):
                raise DataError(path, f"instruction {k} has no '{instr_type}' text", record=name)
            episodes.append(
                Episode(
                    instr_id=f"{path_id}_{k}",
                    dataset="soon",
                    scan=_text(rec, "scan", path, name),
                    path=vps,
                    heading=_angle(rec, "heading", path, name, default=1.52),
                    instruction=_instruction(text, k, path, name),
                    path_id=path_id,
                    goals=goals,
                    obj_id=next(iter(objs.values()), None),
                    extras={"goal_objects": objs, "goal_boxes": boxes},
                )
            )
    return episodes


def annotation_file(data_root: str | os.PathLike, dataset: str, split: str) -> Path:
    """A split's annotation file: the release name, else its ``_enc`` form (``R2R_<split>_enc.json``, also under
    ``<dataset>/annotations/`` as DUET lays it out). The release name is returned when none exists."""
    root = Path(data_root)
    folder, name = {
        "r2r": ("R2R", f"R2R_{split}.json"),
        "r4r": ("R4R", f"R4R_{split}.json"),
        "reverie": ("REVERIE", f"REVERIE_{split}.json"),
        "rxr": ("RxR", f"rxr_{split}_guide.jsonl"),
        "soon": ("SOON", f"{split}.jsonl"),
    }[dataset]
    stem, dot, ext = name.rpartition(".")
    candidates = [
        root / folder / name,
        root / folder / f"{stem}_enc.{ext}",
        root / folder / "annotations" / name,
        root / folder / "annotations" / f"{stem}_enc.{ext}",
    ]
    return next((p for p in candidates if p.is_file()), candidates[0])


SPLIT_NAME = (
    "a split name of the dataset (e.g. val_unseen), not a path: its predictions are written inside the run folder, "
    "as preds/<name>_iter<N>.json"
)


def is_split_name(name) -> bool:
    """Whether ``name`` is a split name (``val_unseen``), not a path: what a validation split must be, since its
    predictions are written inside the run folder as ``preds/<name>_iter<N>.json``."""
    return isinstance(name, str) and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name) is not None and ".." not in name


def split_source(data_root: str | os.PathLike, dataset: str, entry: str) -> Path:
    """The annotation file a training or validation entry reads: a split's file, or the file it names."""
    text = str(entry)
    if "/" in text or "\\" in text or text.endswith((".json", ".jsonl")):
        return Path(text).resolve()
    return annotation_file(data_root, dataset, text).resolve()


def split_problems(data_root, dataset: str, train_splits, val_splits) -> tuple[list[str], list[str]]:
    """(the training entries named twice, the training entries that are validation splits): by the file each
    reads, so that a split and its file's path count as one."""
    seen: dict[Path, str] = {}
    twice = []
    for entry in train_splits:
        source = split_source(data_root, dataset, entry)
        if source in seen:
            twice.append(entry if entry == seen[source] else f"{entry} (= {seen[source]})")
        seen.setdefault(source, entry)
    validation = {split_source(data_root, dataset, v): v for v in val_splits}
    on_val = [
        f"{entry} (validation split {validation[source]})" for source, entry in seen.items() if source in validation
    ]
    return twice, on_val


def validate_episodes(
    episodes: list[Episode], graphs: GraphStore, path: Path, strict: bool = True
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


def load_episodes(
    data_root: str | os.PathLike,
    dataset: str,
    split: str,
    graphs: GraphStore | None = None,
    strict: bool = True,
    report: Callable[[str], None] | None = None,
) -> list[Episode]:
    """Episodes of one split (``annotation_file``), validated against the root's graphs.

    ``strict=False`` drops invalid records and reports their count through ``report``.
    """
    if dataset not in DATASETS:
        raise DataError(data_root, f"unknown dataset {dataset!r}; choose from {', '.join(DATASETS)}")
    return load_episode_file(annotation_file(data_root, dataset, split), dataset, data_root, graphs, strict, report)


def load_episode_file(
    path: str | os.PathLike,
    dataset: str,
    data_root: str | os.PathLike,
    graphs: GraphStore | None = None,
    strict: bool = True,
    report: Callable[[str], None] | None = None,
) -> list[Episode]:
    """Episodes of one annotation file in ``dataset``'s release format (any name: augmentation files too),
    validated against ``data_root``'s graphs (and, for REVERIE, its object boxes). Two records with one instr_id
    are refused: they would be trained on, or scored, twice."""
    path = Path(path)
    graphs = graphs or GraphStore(data_root)
    if dataset in ("r2r", "r4r"):
        records, parse = read_json(path), lambda recs: parse_r2r(recs, path, dataset)
    elif dataset == "reverie":
        from .objects import BBoxIndex  # the REVERIE goal sets need the per-view boxes

        boxes = BBoxIndex(data_root)
        if not boxes.scans():
            raise DataError(
                Path(data_root) / "REVERIE",
                "REVERIE needs the object boxes for its goal sets and "
                "object ids: no BBox/<scan>_<viewpoint>.json files (nor a merged BBoxes.json) here",
            )
        records, parse = read_json(path), lambda recs: parse_reverie(recs, path, boxes.object_viewpoints)
    elif dataset == "rxr":
        records, parse = read_jsonl(path), lambda recs: parse_rxr(recs, path)
    elif dataset == "soon":
        records, parse = read_jsonl(path), lambda recs: parse_soon(recs, path)
    else:
        raise DataError(path, f"unknown dataset {dataset!r}; choose from {', '.join(DATASETS)}")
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
    goalless = [ep for ep in episodes if not ep.has_goal]
    if goalless and len(goalless) < len(episodes):  # a test split has no goal at all; a mix is a damaged record
        if strict:
            raise DataError(
                path,
                f"{len(goalless)} of its {len(episodes)} episodes have no goal (a path of only its start and no "
                "distance) while the others have one: fix or remove that record",
                record=goalless[0].instr_id,
            )
        episodes, skipped = [ep for ep in episodes if ep.has_goal], skipped + len(goalless)
    seen: set[str] = set()
    for ep in episodes:
        if ep.instr_id in seen:
            raise DataError(path, "two records give this instr_id (a duplicated record?)", record=ep.instr_id)
        seen.add(ep.instr_id)
    skipped += bad
    if skipped and report is not None:
        report(f"{path}: skipped {skipped} invalid episode(s)")
    return episodes


def require_goals(episodes: list[Episode], path: str | os.PathLike, split: str, why: str = "be scored") -> None:
    """Refuse (DataError naming the split's file) a split without episodes, or none of whose episodes has a goal:
    a test split (its goals are unreleased), or a validation split whose records lost their paths."""
    if not episodes:
        raise DataError(path, f"split {split} holds no episodes, so it cannot {why}")
    if not any(ep.has_goal for ep in episodes):
        kind = "a test split's goals are unreleased" if split.startswith("test") else "its records lost their paths?"
        raise DataError(
            path,
            f"split {split}: none of its {len(episodes)} episodes has a goal (each path is only its start, with no "
            f"distance), so it cannot {why} ({kind})",
            record=episodes[0].instr_id,
        )


def available_splits(data_root: str | os.PathLike, dataset: str) -> list[str]:
    """The splits a root has for a dataset (release or ``_enc`` names)."""
    template = annotation_file(data_root, dataset, "SPLIT")
    prefix, suffix = template.name.split("SPLIT")
    names = set()
    for folder in (template.parent, template.parent / "annotations"):
        for end in (suffix, suffix.replace(".", "_enc.", 1)):
            names |= {p.name[len(prefix) : len(p.name) - len(end)] for p in folder.glob(f"{prefix}*{end}")}
    return sorted(n for n in names if not n.endswith("_enc"))
