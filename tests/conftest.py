"""Shared fixtures: a tiny dataset root written in the real release formats, and the shared data.

The tiny root (``tiny_root``) has two scans:

- ``scanA``: a0 (0,0) - a1 (2,0) - a2 (5,0) - a3 (5,3) - a4 (2,4) - a1 (a loop), plus a5 (-2,0),
  linked to a0 but not ``included``; all at z = 1.5 m.
- ``scanB``: a triangle b0 (0,0), b1 (0,3), b2 (3,3).

R2R: train (scanA: 3 paths), val_seen (scanA: 1 path), val_unseen (scanB: 3 paths), test (scanB: one
start-only path), 3 instructions each. REVERIE val_unseen: object 7 of scanA (boxed from a2 and a3)
and object 3 of scanB (boxed from b1 and b2); REVERIE train and val_seen: the scanA one; a BBox file for every
included viewpoint.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

TINY_SCANS = {
    "scanA": {
        "nodes": {"a0": (0, 0), "a1": (2, 0), "a2": (5, 0), "a3": (5, 3), "a4": (2, 4), "a5": (-2, 0)},
        "edges": [("a0", "a1"), ("a1", "a2"), ("a2", "a3"), ("a3", "a4"), ("a4", "a1"), ("a0", "a5")],
        "excluded": ["a5"],
    },
    "scanB": {
        "nodes": {"b0": (0, 0), "b1": (0, 3), "b2": (3, 3)},
        "edges": [("b0", "b1"), ("b1", "b2"), ("b0", "b2")],
        "excluded": [],
    },
}
TINY_OBJECTS = {"scanA": {"7": ("dining#table", ["a2", "a3"])}, "scanB": {"3": ("kitchen#cabinet", ["b1", "b2"])}}


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def write_connectivity(path: Path, nodes: dict, edges, excluded=(), z: float = 1.5) -> None:
    """A connectivity JSON: ``nodes`` maps viewpoint -> (x, y) or (x, y, z); ``edges`` are navigable."""
    names = list(nodes)
    pos = {vp: (tuple(xy) + (z,))[:3] for vp, xy in nodes.items()}
    linked = {(a, b) for a, b in edges} | {(b, a) for a, b in edges}
    records = []
    for vp in names:
        x, y, h = pos[vp]
        records.append({
            "image_id": vp,
            "pose": [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, h, 0, 0, 0, 1],
            "included": vp not in excluded,
            "visible": [other != vp for other in names],
            "unobstructed": [(vp, other) in linked for other in names],
            "height": 1.5,
        })
    _write_json(path, records)


def _r2r(scan: str, path_id: int, path: list[str], heading: float) -> dict:
    nodes = TINY_SCANS[scan]["nodes"]
    length = sum(math.dist(nodes[a], nodes[b]) for a, b in zip(path, path[1:]))
    return {"distance": round(length, 2), "scan": scan, "path_id": path_id, "path": path, "heading": heading,
            "instructions": [f"walk along {' '.join(path)} ({k})" for k in range(3)]}


@pytest.fixture
def tiny_root(tmp_path) -> Path:
    """Write the tiny dataset root described in this module's docstring; returns its path."""
    root = tmp_path / "tiny_root"
    for scan, spec in TINY_SCANS.items():
        write_connectivity(root / "connectivity" / f"{scan}_connectivity.json", spec["nodes"], spec["edges"],
                           spec["excluded"])
    (root / "connectivity" / "scans.txt").write_text("\n".join(TINY_SCANS) + "\n")
    splits = {
        "train": [_r2r("scanA", 1, ["a0", "a1", "a2"], 1.571), _r2r("scanA", 2, ["a4", "a1", "a0"], 3.142),
                  _r2r("scanA", 3, ["a0", "a1", "a2", "a3"], 0.0)],
        "val_seen": [_r2r("scanA", 4, ["a2", "a3", "a4"], 0.0)],
        "val_unseen": [_r2r("scanB", 5, ["b0", "b1"], 0.0), _r2r("scanB", 6, ["b1", "b2"], 4.712),
                       _r2r("scanB", 7, ["b0", "b2"], 0.785)],
    }
    for split, records in splits.items():
        _write_json(root / "R2R" / f"R2R_{split}.json", records)
    test = _r2r("scanB", 8, ["b2"], 1.0)
    del test["distance"]
    _write_json(root / "R2R" / "R2R_test.json", [test])
    reverie = []
    for path_id, (scan, obj, path) in enumerate([("scanA", "7", ["a0", "a1", "a2"]), ("scanB", "3", ["b0", "b1"])], 9):
        rec = _r2r(scan, path_id, path, 0.5)
        reverie.append({"id": f"{path_id}_{obj}", "path_id": path_id, "objId": int(obj), "scan": scan,
                        "path": path, "heading": rec["heading"], "instructions": rec["instructions"]})
    _write_json(root / "REVERIE" / "REVERIE_val_unseen.json", reverie)
    for split in ("train", "val_seen"):   # scanA's object
        _write_json(root / "REVERIE" / f"REVERIE_{split}.json", reverie[:1])
    for scan, spec in TINY_SCANS.items():
        for vp in spec["nodes"]:
            if vp in spec["excluded"]:
                continue
            objs = {obj: {"name": name, "visible_pos": [13, 14], "bbox2d": [[100, 120, 80, 60], [0, 110, 40, 70]]}
                    for obj, (name, vps) in TINY_OBJECTS[scan].items() if vp in vps}
            _write_json(root / "REVERIE" / "BBox" / f"{scan}_{vp}.json", {vp: objs})
    return root


@pytest.fixture
def make_graph(tmp_path):
    """``make_graph(nodes, edges, excluded=())`` -> ScanGraph, written and loaded as a connectivity file."""
    from qad.data.graph import load_graph

    def build(nodes: dict, edges, excluded=(), scan: str = "toy"):
        path = tmp_path / "toy_connectivity" / f"{scan}_connectivity.json"
        write_connectivity(path, nodes, edges, excluded)
        return load_graph(path, cache=None)

    return build


def running_in_ci() -> bool:
    """CI sets ``CI=true``; there a test that needs the shared data must not pass by skipping."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


@pytest.fixture
def shared_data() -> Path:
    """The real shared data root; if it is missing, a skip with the reason, or under ``CI=true`` a failure."""
    if not (SHARED_DATA / "connectivity").is_dir():
        reason = f"shared data not found: {SHARED_DATA} has no connectivity/ folder"
        if running_in_ci():
            pytest.fail(f"{reason}; CI (CI=true) runs the shared-data tests, so they may not skip: "
                        "provide ../shared/data beside the checkout", pytrace=False)
        pytest.skip(reason)
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test writes qad's cache under its own tmp dir, never ~/.cache."""
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "qad_cache"))


@pytest.fixture
def tiny_bert(tmp_path):
    """A local BERT folder (config only): 24 wide, so the navigator (32 wide) needs its projection."""
    folder = tmp_path / "tiny-bert"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({
        "model_type": "bert", "architectures": ["BertModel"], "vocab_size": 120, "hidden_size": 24,
        "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 48,
        "max_position_embeddings": 64, "type_vocab_size": 2}))
    return str(folder)
