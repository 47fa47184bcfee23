"""Statistics of a data root (built-in or real) and blind baselines that calibrate its difficulty.

Everything is read through the ordinary readers (GraphStore, load_episodes), so the numbers hold for
what the rest of qad sees.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ...errors import DataError
from ..annotations import load_episodes
from ..graph import GraphStore
from .episodes import R2R_HOPS, R2R_METRES, SUCCESS_M


def _summary(values) -> dict:
    v = np.asarray(list(values), dtype=np.float64)
    if not len(v):
        return {"n": 0}
    return {
        "n": int(len(v)),
        "mean": round(float(v.mean()), 2),
        "min": round(float(v.min()), 2),
        "max": round(float(v.max()), 2),
    }


def world_statistics(
    root: str | os.PathLike,
    datasets=("r2r", "reverie", "rxr", "soon"),
    splits=("train", "val_seen", "val_unseen", "test"),
) -> dict:
    """Viewpoints per house, node degree, edge length, and per dataset/split: paths, path nodes,
    path metres and words per instruction."""
    graphs = GraphStore(root)
    scans = graphs.scans()
    sizes, degree, edge = [], [], []
    for scan in scans:
        g = graphs[scan]
        sizes.append(len(g))
        degree += [len(a) for a in g.adjacency]
        edge += [
            float(np.linalg.norm(g.positions[i] - g.positions[j]))
            for i, a in enumerate(g.adjacency)
            for j in a
            if i < j
        ]
    out: dict[str, Any] = {
        "houses": len(scans),
        "viewpoints_per_house": _summary(sizes),
        "degree": _summary(degree),
        "edge_m": _summary(edge),
        "episodes": {},
    }
    for dataset in datasets:
        for split in splits:
            try:
                eps = load_episodes(root, dataset, split, graphs)
            except Exception:  # a split this root does not have
                continue
            paths = {e.path_id or e.instr_id: e for e in eps}
            metres = [sum(graphs[e.scan].distance(a, b) for a, b in zip(e.path, e.path[1:])) for e in paths.values()]
            out["episodes"][f"{dataset}/{split}"] = {
                "paths": len(paths),
                "instructions": len(eps),
                "nodes": _summary(len(e.path) for e in paths.values()),
                "metres": _summary(metres),
                "words": _summary(len(e.instruction.split()) for e in eps),
            }
    return out


def _walk(graph, start: int, steps: int, rng: np.random.Generator) -> int:
    """A random walk of ``steps`` moves that avoids stepping straight back when it can."""
    node, prev = start, -1
    for _ in range(steps):
        nbrs = [j for j in graph.adjacency[node] if j != prev] or graph.adjacency[node]
        if not nbrs:
            break
        node, prev = nbrs[int(rng.integers(len(nbrs)))], node
    return node


def _success(graph, end: int, goals: list[int], dataset: str) -> bool:
    """REVERIE: the end is a goal viewpoint; others: within 3 m (along the graph) of a goal."""
    if dataset == "reverie":
        return end in goals
    return bool(min(graph.dist[end, j] for j in goals) < SUCCESS_M)


def blind_success(
    root: str | os.PathLike, dataset: str = "r2r", split: str = "val_unseen", seed: int = 0, repeats: int = 5
) -> dict:
    """Success rates (%) of agents that ignore the instruction (success as the dataset's evaluator has it:
    REVERIE the end is a goal viewpoint, others the end is within 3 m of a goal along the graph):

    - ``random_walk``: as many random moves as the reference path has edges (never turning straight
      back), from the episode's start;
    - ``random_walk_long``: twice that many;
    - ``known_length``: stop at a random viewpoint whose distance from the start is within 1 m of the
      reference path's length (an oracle for how far to go, not where).
    """
    graphs = GraphStore(root)
    eps = [e for e in load_episodes(root, dataset, split, graphs) if e.goals]
    rng = np.random.default_rng(seed)
    hits = {"random_walk": 0, "random_walk_long": 0, "known_length": 0}
    trials = 0
    for e in eps:
        g = graphs[e.scan]
        s = g.idx(e.start)
        goals = [g.idx(v) for v in e.goals]
        steps = len(e.path) - 1
        length = sum(g.distance(a, b) for a, b in zip(e.path, e.path[1:]))
        ring = np.flatnonzero(np.abs(g.dist[s] - length) <= 1.0)
        for _ in range(repeats):
            trials += 1
            ends = (
                ("random_walk", _walk(g, s, steps, rng)),
                ("random_walk_long", _walk(g, s, 2 * steps, rng)),
                ("known_length", int(rng.choice(ring)) if len(ring) else s),
            )
            for name, end in ends:
                hits[name] += _success(g, end, goals, dataset)
    return {k: round(100.0 * v / max(trials, 1), 1) for k, v in hits.items()} | {"episodes": len(eps)}


def blind_bound(root: str | os.PathLike, split: str = "val_unseen") -> float | None:
    """The built-in world's map-aware blind bound (SR %): the mean over the split's R2R episodes of
    ``Scene.blind_bounds`` at the episode's start, i.e. the success of an agent that knows the house and how
    the world draws goals, but not the instruction, and stops at the best viewpoint for it. None for a root
    that is not a built world of this generator's version (the bound is the generator's, not the files')."""
    from .build import WORLD_VERSION, read_manifest, world_scenes

    try:
        if read_manifest(root).get("version") != WORLD_VERSION:
            return None
    except DataError:
        return None
    starts: dict[str, list[str]] = {}
    for e in load_episodes(root, "r2r", split):
        starts.setdefault(e.scan, []).append(e.start)
    values = []
    for _, scene in world_scenes(root):
        if scene.house.scan in starts:
            bounds = scene.blind_bounds(scene.eligible(R2R_HOPS, R2R_METRES))
            values += [bounds[scene.graph.idx(vp)] for vp in starts[scene.house.scan]]
    return round(100.0 * float(np.mean(values)), 1) if values else None
