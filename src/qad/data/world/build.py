"""Write the built-in world: a data root in the real release formats (connectivity, R2R, REVERIE with
BBox, RxR guide JSONL, SOON JSONL), built in a temporary folder and renamed into place."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import ConfigError
from ...paths import cache_dir
from ..geometry import soon_angles
from ..graph import load_graph
from .episodes import R2R_HOPS, R2R_METRES, SOON_HOPS, SOON_METRES, Scene
from .language import r2r_instructions, reverie_instructions, rxr_instruction, soon_instruction
from .layout import connectivity_records, make_house, viewpoint_boxes, visibility

WORLD_VERSION = 5  # 5: SOON boxes carry target corners (the other datasets as in 4)
MANIFEST = "WORLD.json"
SPLITS = ("train", "val_seen", "val_unseen", "test")
DATASETS = ("r2r", "reverie", "soon", "rxr")
SOON_GOAL_RANGE = 2.0  # SOON goal viewpoints: those boxing the target within this many metres of it


@dataclass(frozen=True)
class WorldSize:
    """Houses per split group and paths per house: ``paths[dataset]`` = (train, val_seen, val_unseen, test)."""

    train_houses: int
    val_unseen_houses: int
    test_houses: int
    paths: dict


SIZES = {
    "tiny": WorldSize(
        2, 1, 1, {"r2r": (14, 3, 14, 14), "reverie": (8, 2, 8, 8), "soon": (4, 1, 4, 4), "rxr": (4, 1, 4, 4)}
    ),
    "small": WorldSize(
        6, 2, 2, {"r2r": (60, 8, 45, 45), "reverie": (40, 5, 30, 30), "soon": (15, 3, 12, 12), "rxr": (15, 3, 12, 12)}
    ),
    "full": WorldSize(
        40, 8, 8, {"r2r": (100, 8, 88, 88), "reverie": (70, 6, 50, 50), "soon": (30, 4, 25, 25), "rxr": (30, 4, 25, 25)}
    ),
}


def _json(data) -> str:
    return json.dumps(data, ensure_ascii=False)


def _house_splits(size: WorldSize) -> list[str]:
    return ["train"] * size.train_houses + ["val_unseen"] * size.val_unseen_houses + ["test"] * size.test_houses


def soon_target(thing, viewer: np.ndarray) -> dict:
    """A SOON box's ``target``: the centre and four corners of the thing as seen from ``viewer`` (its angular
    half-width and half-height from its size and distance), in SOON's units (``geometry.soon_angles``)."""
    rel = thing.pos - viewer
    flat = math.hypot(rel[0], rel[1])
    h, e = math.atan2(rel[0], rel[1]) % (2 * math.pi), math.atan2(rel[2], flat)
    dist = max(float(np.linalg.norm(rel)), 0.1)
    dh, de = math.atan2(thing.size[0] / 2, dist), math.atan2(thing.size[1] / 2, dist)

    def point(heading: float, elevation: float) -> dict:
        u, v = soon_angles(heading, elevation)
        return {"heading": round(u, 5), "elevation": round(v, 5)}

    return {
        "center": point(h, e),
        "left_top": point(h - dh, e + de),
        "right_top": point(h + dh, e + de),
        "right_bottom": point(h + dh, e - de),
        "left_bottom": point(h - dh, e - de),
    }


def _rng(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(list(key))))


def world_houses(seed: int, size: str):
    """The houses of a world, in order: ``(split group, House)`` with group train/val_unseen/test."""
    for house_no, group in enumerate(_house_splits(SIZES[size])):
        yield group, make_house(_rng(seed, house_no))


def _soon_boxes(scene: Scene, path: list[int], oid: int) -> list[dict]:
    """A SOON episode's ``bboxes``: the thing ``oid`` as seen from its goal viewpoints (the path's end and every
    viewpoint that sees it within ``SOON_GOAL_RANGE``), in viewpoint order."""
    vps = scene.graph.viewpoints
    thing = scene.house.things[oid]
    close = [
        i
        for i in scene.seen_from[oid]
        if i == path[-1] or np.linalg.norm(thing.pos[:2] - scene.house.pos[i, :2]) <= SOON_GOAL_RANGE
    ]
    return [
        {
            "image_id": vps[i],
            "obj_name": thing.name.replace("#", " "),
            "target": soon_target(thing, scene.house.pos[i]),
            "pseudo_label": {"obj_id": str(oid), "idx": j},
        }
        for j, i in enumerate(sorted(close, key=lambda i: vps[i]))
    ]


class _Episodes:
    """Episode records of all datasets and splits, numbered in the order they are made."""

    def __init__(self):
        self.records: dict[tuple[str, str], list] = {(d, s): [] for d in DATASETS for s in SPLITS}
        self.next_path_id = 1
        self.next_instruction_id = 0

    def path_id(self) -> int:
        self.next_path_id += 1
        return self.next_path_id - 1

    def add(self, scene: Scene, split: str, seed: int, house_no: int, size: WorldSize, used: dict) -> None:
        k = SPLITS.index(split)
        make = {"r2r": self._r2r, "reverie": self._reverie, "soon": self._soon}
        for d_no, dataset in enumerate(DATASETS):
            rng = _rng(seed, house_no, d_no, k)
            n = size.paths[dataset][k]
            pool = used.setdefault(dataset, set())
            make.get(dataset, self._rxr)(scene, rng, n, pool, self.records[dataset, split])

    def _r2r(self, scene: Scene, rng: np.random.Generator, n: int, pool: set, out: list) -> None:
        vps = scene.graph.viewpoints
        for path in scene.sample_r2r(rng, n, pool):
            heading = round(float(rng.uniform(0, 2 * math.pi)), 3)
            texts = r2r_instructions(scene.route(path, heading), rng)
            out.append(
                {
                    "distance": round(scene.path_metres(path), 2),
                    "scan": scene.house.scan,
                    "path_id": self.path_id(),
                    "path": [vps[i] for i in path],
                    "heading": heading,
                    "instructions": texts,
                }
            )

    def _reverie(self, scene: Scene, rng: np.random.Generator, n: int, pool: set, out: list) -> None:
        vps = scene.graph.viewpoints
        for path, oid in scene.sample_object_goals(rng, n, pool, R2R_HOPS, R2R_METRES):
            heading = round(float(rng.uniform(0, 2 * math.pi)), 3)
            pid = self.path_id()
            out.append(
                {
                    "distance": round(scene.path_metres(path), 2),
                    "scan": scene.house.scan,
                    "id": f"{pid}_{oid}",
                    "path_id": pid,
                    "objId": oid,
                    "path": [vps[i] for i in path],
                    "heading": heading,
                    "instructions": reverie_instructions(scene.target(oid), rng),
                }
            )

    def _soon(self, scene: Scene, rng: np.random.Generator, n: int, pool: set, out: list) -> None:
        vps = scene.graph.viewpoints
        for path, oid in scene.sample_object_goals(rng, n, pool, SOON_HOPS, SOON_METRES):
            heading = round(float(rng.uniform(0, 2 * math.pi)), 3)
            target = scene.target(oid)
            out.append(
                {
                    "path_id": self.path_id(),
                    "scan": scene.house.scan,
                    "path": [vps[i] for i in path],
                    "heading": heading,
                    "distance": round(scene.path_metres(path), 2),
                    "instructions": [{"full": soon_instruction(target, rng)}],
                    "bboxes": _soon_boxes(scene, path, oid),
                }
            )

    def _rxr(self, scene: Scene, rng: np.random.Generator, n: int, pool: set, out: list) -> None:
        vps = scene.graph.viewpoints
        for path in scene.sample_rxr(rng, n, pool):
            heading = round(float(rng.uniform(0, 2 * math.pi)), 3)
            self.next_instruction_id += 1
            out.append(
                {
                    "instruction_id": self.next_instruction_id - 1,
                    "path_id": self.path_id(),
                    "scan": scene.house.scan,
                    "path": [vps[i] for i in path],
                    "heading": heading,
                    "instruction": rxr_instruction(scene.route(path, heading), rng),
                    "language": "en-US",
                }
            )

    def write(self, root: Path) -> None:
        for split in SPLITS:
            (root / "R2R" / f"R2R_{split}.json").write_text(_json(self.records["r2r", split]))
            (root / "REVERIE" / f"REVERIE_{split}.json").write_text(_json(self.records["reverie", split]))
            (root / "SOON" / f"{split}.jsonl").write_text("".join(_json(r) + "\n" for r in self.records["soon", split]))
            (root / "RxR" / f"rxr_{split}_guide.jsonl").write_text(
                "".join(_json(r) + "\n" for r in self.records["rxr", split])
            )


def _write_world(tmp: Path, seed: int, size_name: str, size: WorldSize, report) -> dict:
    for sub in ("connectivity", "R2R", "REVERIE/BBox", "SOON", "RxR"):
        (tmp / sub).mkdir(parents=True, exist_ok=True)
    splits: dict = {}
    episodes, viewpoints, scans = _Episodes(), 0, set()
    for house_no, (group, house) in enumerate(world_houses(seed, size_name)):
        if house.scan in scans:
            raise RuntimeError(f"scan id {house.scan} drawn twice")
        scans.add(house.scan)
        conn = tmp / "connectivity" / f"{house.scan}_connectivity.json"
        conn.write_text(_json(connectivity_records(house, visibility(house))))
        graph = load_graph(conn, cache=None)
        boxes = viewpoint_boxes(house)
        for i, objs in boxes.items():
            vp = house.vp_ids[i]
            (tmp / "REVERIE" / "BBox" / f"{house.scan}_{vp}.json").write_text(_json({vp: objs}))
        scene = Scene(house, graph, boxes)
        used: dict = {}
        for split in ("train", "val_seen") if group == "train" else (group,):
            episodes.add(scene, split, seed, house_no, size, used)
        splits.setdefault(group, []).append(house.scan)
        viewpoints += len(graph)
        if report:
            report(f"house {house_no + 1}/{len(_house_splits(size))}: {house.scan} ({group}, {len(graph)} viewpoints)")
    episodes.write(tmp)
    (tmp / "connectivity" / "scans.txt").write_text("".join(s + "\n" for s in sorted(scans)))
    counts = {d: {s: len(episodes.records[d, s]) for s in SPLITS} for d in DATASETS}
    manifest = {
        "format": "qad built-in world",
        "version": WORLD_VERSION,
        "seed": seed,
        "size": size_name,
        "houses": {k: sorted(v) for k, v in splits.items()},
        "viewpoints": viewpoints,
        "paths": counts,
    }
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def read_manifest(root: str | os.PathLike) -> dict:
    """The WORLD.json of a built world; DataError if the folder is not one."""
    from ...paths import read_json

    return read_json(Path(root) / MANIFEST, missing="not a built world (no WORLD.json)")


def world_scenes(root: str | os.PathLike):
    """The houses of a built world root, each with its graph as the root stores it: ``(split group, Scene)``
    in build order (the generator is re-run from the manifest's seed and size; nothing is read but the
    manifest and the connectivity files)."""
    root = Path(root)
    manifest = read_manifest(root)
    for group, house in world_houses(manifest["seed"], manifest["size"]):
        graph = load_graph(root / "connectivity" / f"{house.scan}_connectivity.json", cache=None)
        yield group, Scene(house, graph, viewpoint_boxes(house))


def build_features_for(root: Path, progress: bool = False) -> bool:
    """Build the root's observation features when the feature builder is installed; False if it is not."""
    if importlib.util.find_spec("qad.data.feature_builder") is None:
        warnings.warn("qad.data.feature_builder is not available: the world was built without features", stacklevel=1)
        return False
    from ..feature_builder import ensure_features

    ensure_features(root, progress=progress)
    return True


def build_world(
    out_dir: str | os.PathLike, seed: int = 0, size: str = "small", features: bool = True, report=None
) -> Path:
    """Generate the built-in world into ``out_dir`` (replacing a world built there before) and return it.

    ``size``: ``small`` (10 houses, seconds), ``full`` (56 houses, R2R-sized) or ``tiny`` (4 houses, for
    tests). Byte-identical for a seed. ``report(line)`` receives progress lines.
    """
    if size not in SIZES:
        raise ConfigError(f"unknown world size {size!r}; choose from {', '.join(SIZES)}")
    out = Path(out_dir)
    check_out_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.building-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write_world(tmp, int(seed), size, SIZES[size], report)
        _move_into_place(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if features:
        build_features_for(out, progress=report is not None)
    return out


def is_world(root: Path) -> bool:
    """Whether ``root`` holds a world a previous build wrote (its WORLD.json manifest)."""
    from ...errors import DataError

    try:
        manifest = read_manifest(root)
    except DataError:
        return False
    return isinstance(manifest, dict) and manifest.get("format") == "qad built-in world"


def check_out_dir(out: Path) -> None:
    """``out`` may be built into: absent, an empty folder, or a previous world (which the build replaces).
    Anything else is refused before anything is written or deleted."""
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder; choose another --out")
    if any(out.iterdir()) and not is_world(out):
        raise ConfigError(
            f"{out}: not a built world (a folder that is not empty, without the {MANIFEST} of a "
            "previous build); nothing was changed: choose another --out"
        )


def _move_into_place(tmp: Path, out: Path) -> None:
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.exists():
        if any(out.iterdir()):
            os.rename(out, old)
        else:
            out.rmdir()
    try:
        os.rename(tmp, out)
    except OSError:
        if not (out / MANIFEST).exists():  # another builder did not win the race either
            raise
    shutil.rmtree(old, ignore_errors=True)


def world_name(size: str = "small", seed: int = 0) -> str:
    """The cache folder name of a built-in world: ``<size>-seed<seed>-v<WORLD_VERSION>``."""
    return f"{size}-seed{seed}-v{WORLD_VERSION}"


def world_root(size: str = "small", seed: int = 0) -> Path:
    """The built-in world of ``size`` and ``seed`` under ``cache_dir()/world``, built (with its features) on first
    use; ``default_world_root()`` is the small one, the demo evaluates on the full one."""
    root = cache_dir() / "world" / world_name(size, seed)
    if not (root / MANIFEST).exists():
        start = time.time()
        print(f"qad: building the built-in world in {root} (once) ...", file=sys.stderr, flush=True)
        build_world(root, seed=seed, size=size, features=False)
        try:
            build_features_for(root)
        except ConfigError as exc:  # e.g. no text encoder installed: commands that need features say so
            warnings.warn(f"built-in world has no features yet: {exc}", stacklevel=1)
        print(f"qad: built-in world ready ({time.time() - start:.0f} s)", file=sys.stderr, flush=True)
    return root


def default_world_root() -> Path:
    """The built-in world used when no data root is given: size small, seed 0, built on first use
    under ``cache_dir()/world``."""
    return world_root("small", 0)
