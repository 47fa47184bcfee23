"""Navigation metrics of one trajectory, and their aggregation over a split.

A trajectory is a list of viewpoint ids, start first; consecutive duplicates (turning in place)
are allowed. Distances are the scan graph's shortest-path distances in metres.

Per episode (``score_episode``) rates are fractions in [0, 1]; ``summarize`` reports them x100 and
lengths/errors in metres:

- TL: sum of ``d(p_k, p_k+1)`` over consecutive trajectory viewpoints.
- NE: ``d(final, goal)`` (nearest goal when there are several).
- SR: NE < 3 m. OSR: some trajectory viewpoint is within 3 m of the goal.
- SPL (the official definition): ``SR * d(start, goal) / max(TL, d(start, goal))``. DUET uses the
  annotated path length (and a 0.01 floor) instead of ``d(start, goal)``; the two agree on R2R up to
  the annotation's rounding but differ on R4R/RxR, whose reference paths are not shortest paths.
- nDTW: ``exp(-DTW(P, R) / (3 |R|))`` with DTW cost ``d``; sDTW = SR * nDTW.
- CLS: ``PC * LS`` with ``PC = mean_r exp(-min_p d(r, p) / 3)``, ``EPL = PC * PL(R)`` and
  ``LS = EPL / (EPL + |EPL - PL(P)|)``.
  nDTW and CLS collapse consecutive duplicate viewpoints first, so turning in place changes neither.
- REVERIE/SOON (goal sets): SR = the final viewpoint is a goal (no distance threshold), OSR = some
  trajectory viewpoint is, SPL uses ``d(start, nearest goal)``; RGS = ``str(pred_objid) ==
  str(obj_id)`` and RGSPL = RGS times SPL's length weight.

``outcome`` sorts each episode into success / passed the goal / stopped short / left the path and counts the
reference's decisions it followed before departing (the evaluator's ``outcomes``: departure rate per decision).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..data.annotations import Episode
from ..data.graph import ScanGraph

SUCCESS_DISTANCE = 3.0
GOAL_SET_DATASETS = ("reverie", "soon")
NAV_KEYS = ("tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw", "cls")
GROUNDING_KEYS = ("rgs", "rgspl")
LABELS = {"tl": "TL", "ne": "NE", "sr": "SR", "osr": "OSR", "spl": "SPL", "ndtw": "nDTW", "sdtw": "sDTW",
          "cls": "CLS", "rgs": "RGS", "rgspl": "RGSPL"}
RATE_KEYS = frozenset(("sr", "osr", "spl", "ndtw", "sdtw", "cls", "rgs", "rgspl"))


def _indices(graph: ScanGraph, viewpoints: Sequence[str]) -> np.ndarray:
    return np.asarray([graph.idx(vp) for vp in viewpoints], dtype=np.int64)


def _collapse(idx: np.ndarray) -> np.ndarray:
    """Drop consecutive repeats: ``[a, a, b, b, a] -> [a, b, a]``."""
    if len(idx) == 0:
        return idx
    keep = np.concatenate([[True], idx[1:] != idx[:-1]])
    return idx[keep]


def _path_length(graph: ScanGraph, idx: np.ndarray) -> float:
    return float(graph.dist[idx[:-1], idx[1:]].sum()) if len(idx) > 1 else 0.0


def path_length(graph: ScanGraph, viewpoints: Sequence[str]) -> float:
    """Sum of shortest distances between consecutive viewpoints, metres."""
    return _path_length(graph, _indices(graph, viewpoints))


def length_weight(shortest: float, length: float) -> float:
    """SPL's weight ``shortest / max(length, shortest)``; 1 when both are 0 (start is the goal)."""
    denom = max(length, shortest)
    return 1.0 if denom <= 0 else shortest / denom


def _dtw(graph: ScanGraph, pred: np.ndarray, ref: np.ndarray) -> float:
    cost = graph.dist[np.ix_(ref, pred)]  # [R, P]
    acc = np.full((len(ref) + 1, len(pred) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(ref) + 1):
        for j in range(1, len(pred) + 1):
            acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[-1, -1])


def ndtw(graph: ScanGraph, trajectory: Sequence[str], reference: Sequence[str]) -> float:
    """Normalised dynamic time warping in [0, 1] between a trajectory and a reference path."""
    pred = _collapse(_indices(graph, trajectory))
    ref = _collapse(_indices(graph, reference))
    return math.exp(-_dtw(graph, pred, ref) / (SUCCESS_DISTANCE * len(ref)))


def cls(graph: ScanGraph, trajectory: Sequence[str], reference: Sequence[str]) -> float:
    """Coverage weighted by length score, in [0, 1]."""
    pred = _collapse(_indices(graph, trajectory))
    ref = _collapse(_indices(graph, reference))
    coverage = float(np.exp(-graph.dist[np.ix_(ref, pred)].min(axis=1) / SUCCESS_DISTANCE).mean())
    expected = coverage * _path_length(graph, ref)
    denom = expected + abs(expected - _path_length(graph, pred))
    return coverage * (expected / denom if denom > 0 else 1.0)


def score_episode(graph: ScanGraph, episode: Episode, trajectory_viewpoints: Sequence[str],
                  pred_objid=None) -> dict:
    """Metrics of one trajectory (rates as fractions); RGS/RGSPL only for REVERIE/SOON episodes.

    The trajectory is trusted (the evaluator checks submissions); ``episode.goals`` must be non-empty.
    """
    if not episode.goals:
        raise ValueError(f"episode {episode.instr_id} has no goal to score against")
    traj = _indices(graph, trajectory_viewpoints)
    if len(traj) == 0:
        raise ValueError(f"episode {episode.instr_id}: empty trajectory")
    goals = _indices(graph, episode.goals)
    to_goal = graph.dist[:, goals].min(axis=1)  # [N] distance of every node to the nearest goal
    start = graph.idx(episode.start)
    final = int(traj[-1])
    tl = _path_length(graph, traj)
    shortest = float(to_goal[start])
    if episode.dataset in GOAL_SET_DATASETS:
        goal_set = set(goals.tolist())
        success = float(final in goal_set)
        oracle = float(any(int(i) in goal_set for i in traj))
    else:
        success = float(to_goal[final] < SUCCESS_DISTANCE)
        oracle = float(to_goal[traj].min() < SUCCESS_DISTANCE)
    weight = length_weight(shortest, tl)
    dtw_score = ndtw(graph, trajectory_viewpoints, episode.path)
    out = {
        "tl": tl, "ne": float(to_goal[final]), "sr": success, "osr": oracle, "spl": success * weight,
        "ndtw": dtw_score, "sdtw": success * dtw_score, "cls": cls(graph, trajectory_viewpoints, episode.path),
    }
    if episode.dataset in GOAL_SET_DATASETS:
        grounded = float(pred_objid is not None and episode.obj_id is not None
                         and str(pred_objid) == str(episode.obj_id))
        out.update(rgs=grounded, rgspl=grounded * weight)
    return out


OUTCOMES = ("success", "passed the goal", "stopped short", "left the path")
DEPARTURES = ("wrong move", "stopped early", "no stop at the end")


def outcome(graph: ScanGraph, episode: Episode, trajectory_viewpoints: Sequence[str], scores: dict) -> dict:
    """Where an episode went wrong, from its ``score_episode`` scores.

    ``outcome``: ``success``; ``passed the goal`` (it came within reach of the goal but ended elsewhere);
    ``stopped short`` (it never left the reference path and ended before the goal); or ``left the path``.
    ``followed``: how many of the reference's decisions it made before its first departure, in
    ``0..len(path)``: ``len(path) - 1`` moves along the path, then stopping at its end (so ``len(path)`` means it
    walked the reference exactly; stopping early or moving elsewhere at decision ``t`` gives ``t``).
    ``departure``: how it first left the reference, one of ``DEPARTURES`` (None if it never did)."""
    traj = _collapse(_indices(graph, trajectory_viewpoints)).tolist()
    reference = _indices(graph, episode.path).tolist()
    if scores["sr"]:
        kind = "success"
    elif scores["osr"]:
        kind = "passed the goal"
    elif set(traj) <= set(reference):
        kind = "stopped short"
    else:
        kind = "left the path"
    agree = 0
    while agree < len(reference) and agree < len(traj) and traj[agree] == reference[agree]:
        agree += 1
    if agree == len(reference) == len(traj):
        departure = None
    elif agree == len(reference):
        departure = "no stop at the end"
    else:
        departure = "stopped early" if agree == len(traj) else "wrong move"
    # ``agree`` viewpoints agree; a trajectory that agrees everywhere and ends there also made the stop
    return {"outcome": kind, "followed": max(0, agree - 1 + (departure is None)), "departure": departure}


def summarize_outcomes(outcomes: Sequence[dict], lengths: Sequence[int]) -> dict:
    """Percent of episodes per outcome (``OUTCOMES`` order); ``departures``: for each decision ``t`` of the
    reference, ``[episodes that reached it, percent of them that departed there]`` (``lengths``: the reference
    paths' viewpoint counts, which are also their decision counts); ``departure_kinds``: percent of episodes
    per way of departing (``DEPARTURES``)."""
    def percent(key: str, kind) -> float:
        return 100.0 * sum(o[key] == kind for o in outcomes) / max(1, len(outcomes))

    out: dict = {kind: percent("outcome", kind) for kind in OUTCOMES}
    departures = []
    for t in range(max(lengths, default=0)):
        reached = [o["followed"] for o, n in zip(outcomes, lengths) if n > t and o["followed"] >= t]
        departures.append([len(reached), 100.0 * sum(f == t for f in reached) / max(1, len(reached))])
    out["departures"] = departures
    out["departure_kinds"] = {kind: percent("departure", kind) for kind in DEPARTURES}
    return out


def summarize(per_episode: Sequence[dict]) -> dict:
    """Means over episodes of every metric key they all share; rates x100, plus ``num_episodes``."""
    summary: dict = {}
    if per_episode:
        keys = [k for k in NAV_KEYS + GROUNDING_KEYS if all(k in ep for ep in per_episode)]
        for key in keys:
            mean = float(np.mean([ep[key] for ep in per_episode]))
            summary[key] = 100.0 * mean if key in RATE_KEYS else mean
    summary["num_episodes"] = len(per_episode)
    return summary
