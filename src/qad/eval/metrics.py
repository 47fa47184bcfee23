"""Navigation metrics of one trajectory, and their aggregation over a split, under a named protocol.

A trajectory is a list of viewpoint ids, start first; consecutive duplicates (turning in place) are allowed and
kept, as the official tools keep them. Distances are the scan graph's shortest-path distances in metres. Per episode
(``score_episode``) rates are fractions in [0, 1]; ``summarize`` reports them x100 and lengths/errors in metres.
``docs/metrics.md`` has every definition with its source, one line each.

Protocols (``PROTOCOLS``; ``official`` is the default everywhere):

- ``official``: each dataset's own evaluator. R2R/R4R/RxR: the simulator's ``tasks/R2R/eval.py`` (NE to the path's
  end, SR = NE < 3 m, SPL = SR * sp / max(TL, sp) with sp = d(start, end)); nDTW / sDTW from Ilharco et al.'s
  ``dtw.py`` (the RxR reference: DTW over the raw viewpoint list, sDTW's success d(final, end) <= 3 m); CLS from
  Jain et al. REVERIE: the release's ``eval_release.py`` (SR = the final viewpoint sees the object, OSR = some
  viewpoint does, NE = d(final, path's end), SPL = SR * sp / max(TL, sp) with sp = d(start, path's end), RGS =
  ``str(objId) == str(predObjId)``, RGSPL = RGS * sp / max(TL, sp), without SR). SOON: the release's ``eval.py``
  (the goal is the path's end, or the final viewpoint where that is one of the target's box viewpoints; SR = NE <
  3 m; OSR from the trajectory viewpoint nearest the path's end; SPL = SR * sp / max(TL, sp, 0.01) with
  sp = d(start, goal); RGS = the predicted object direction lies inside the target's box at the final viewpoint;
  RGSPL = RGS * SPL).
- ``duet``: DUET's ``*/env.py``, the variant most papers on these benchmarks report. It differs in the length
  weight of SPL / RGSPL, ``L / max(TL, L, 0.01)`` with L the reference path's length (REVERIE, R2R, R4R, RxR), and
  in sDTW = SR * nDTW. SOON is scored alike under both.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..data.annotations import Episode
from ..data.graph import ScanGraph
from ..errors import ConfigError

SUCCESS_DISTANCE = 3.0
PROTOCOLS = ("official", "duet")
DEFAULT_PROTOCOL = "official"
GOAL_SET_DATASETS = ("reverie", "soon")
NAV_KEYS = ("tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw", "cls")
GROUNDING_KEYS = ("rgs", "rgspl")
LABELS = {
    "tl": "TL",
    "ne": "NE",
    "sr": "SR",
    "osr": "OSR",
    "spl": "SPL",
    "ndtw": "nDTW",
    "sdtw": "sDTW",
    "cls": "CLS",
    "rgs": "RGS",
    "rgspl": "RGSPL",
}
RATE_KEYS = frozenset(("sr", "osr", "spl", "ndtw", "sdtw", "cls", "rgs", "rgspl"))


def check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol {protocol!r}: one of {', '.join(PROTOCOLS)}")
    return protocol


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


def floored_weight(reference: float, length: float) -> float:
    """DUET's and SOON's weight ``reference / max(length, reference, 0.01)``."""
    return reference / max(length, reference, 0.01)


def ndtw(graph: ScanGraph, trajectory: Sequence[str], reference: Sequence[str]) -> float:
    """Normalised dynamic time warping in [0, 1] between a trajectory and a reference path, over the raw viewpoint
    lists (a turn in place repeats a viewpoint and so adds its cost again, as in ``dtw.py``)."""
    return graph.ndtw(_indices(graph, trajectory).tolist(), _indices(graph, reference).tolist(), SUCCESS_DISTANCE)


def cls(graph: ScanGraph, trajectory: Sequence[str], reference: Sequence[str]) -> float:
    """Coverage weighted by length score, in [0, 1] (Jain et al. 2019; DUET's ``cal_cls``)."""
    pred, ref = _indices(graph, trajectory), _indices(graph, reference)
    coverage = float(np.exp(-graph.dist[np.ix_(ref, pred)].min(axis=1) / SUCCESS_DISTANCE).mean())
    expected = coverage * _path_length(graph, ref)
    denom = expected + abs(expected - _path_length(graph, pred))
    return coverage * (expected / denom if denom > 0 else 1.0)


def _inside(point: tuple[float, float], polygon: Sequence[tuple[float, float]]) -> bool:
    """Whether ``point`` lies strictly inside ``polygon`` (its boundary excluded, as shapely's ``contains``)."""
    x, y = point
    n, inside = len(polygon), False
    for k in range(n):
        (x1, y1), (x2, y2) = polygon[k], polygon[(k + 1) % n]
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        if cross == 0 and min(x1, x2) <= x <= max(x1, x2) and min(y1, y2) <= y <= max(y1, y2):
            return False  # on an edge
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def score_episode(
    graph: ScanGraph,
    episode: Episode,
    trajectory_viewpoints: Sequence[str],
    pred_objid=None,
    obj_direction: tuple[float, float] | None = None,
    protocol: str = DEFAULT_PROTOCOL,
) -> dict:
    """Metrics of one trajectory (rates as fractions) under ``protocol`` (see the module docstring); RGS/RGSPL for
    REVERIE (``pred_objid``) and SOON (``obj_direction``: the predicted object's heading and elevation, in the units
    of the annotation's box corners). The trajectory is trusted (the evaluator checks submissions)."""
    check_protocol(protocol)
    if not episode.goals:
        raise ValueError(f"episode {episode.instr_id} has no goal to score against")
    traj = _indices(graph, trajectory_viewpoints)
    if len(traj) == 0:
        raise ValueError(f"episode {episode.instr_id}: empty trajectory")
    start, final, end = graph.idx(episode.start), int(traj[-1]), graph.idx(episode.path[-1])
    tl = _path_length(graph, traj)
    reference_length = path_length(graph, episode.path)
    out: dict = {"tl": tl}
    if episode.dataset == "reverie":
        goal_set = set(_indices(graph, episode.goals).tolist())
        success, oracle = float(final in goal_set), float(any(int(i) in goal_set for i in traj))
        out["ne"] = float(graph.dist[final, end])
        weight = (
            length_weight(float(graph.dist[start, end]), tl)
            if protocol == "official"
            else floored_weight(reference_length, tl)
        )
        grounded = float(
            pred_objid is not None and episode.obj_id is not None and str(pred_objid) == str(episode.obj_id)
        )
        out.update(rgs=grounded, rgspl=grounded * weight)
    elif episode.dataset == "soon":
        nearest = int(traj[int(np.argmin(graph.dist[traj, end]))])  # the first of the nearest to the path's end
        boxes = episode.extras.get("goal_boxes", {})
        final_vp = graph.viewpoints[final]
        goal = final if final_vp in boxes else end
        out["ne"] = float(graph.dist[final, goal])
        success = float(out["ne"] < SUCCESS_DISTANCE)
        oracle = float(graph.dist[nearest, goal] < SUCCESS_DISTANCE)
        weight = floored_weight(float(graph.dist[start, goal]), tl)
        grounded = float(
            obj_direction is not None
            and final_vp in boxes
            and _inside((obj_direction[0], obj_direction[1]), boxes[final_vp])
        )
        out.update(rgs=grounded, rgspl=grounded * success * weight)
    else:
        to_end = graph.dist[:, end]
        out["ne"] = float(to_end[final])
        success = float(to_end[final] < SUCCESS_DISTANCE)
        oracle = float(to_end[traj].min() < SUCCESS_DISTANCE)
        weight = (
            length_weight(float(to_end[start]), tl) if protocol == "official" else floored_weight(reference_length, tl)
        )
    dtw_score = ndtw(graph, trajectory_viewpoints, episode.path)
    dtw_success = float(graph.dist[final, end] <= SUCCESS_DISTANCE) if protocol == "official" else success
    out.update(
        sr=success,
        osr=oracle,
        spl=success * weight,
        ndtw=dtw_score,
        sdtw=dtw_success * dtw_score,
        cls=cls(graph, trajectory_viewpoints, episode.path),
    )
    return {k: out[k] for k in (*NAV_KEYS, *GROUNDING_KEYS) if k in out}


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


def summarize(per_episode: Sequence[dict], protocol: str = DEFAULT_PROTOCOL) -> dict:
    """Means over episodes of every metric key they all share; rates x100, plus ``num_episodes`` and the
    ``protocol`` they were scored under."""
    summary: dict = {"protocol": check_protocol(protocol)}
    if per_episode:
        keys = [k for k in NAV_KEYS + GROUNDING_KEYS if all(k in ep for ep in per_episode)]
        for key in keys:
            mean = float(np.mean([ep[key] for ep in per_episode]))
            summary[key] = 100.0 * mean if key in RATE_KEYS else mean
    summary["num_episodes"] = len(per_episode)
    return summary
