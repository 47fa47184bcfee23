"""Experts: the action that leads to the goal, for imitation and DAgger supervision.

``teacher_path_action``: the next node of the reference path (teacher forcing).
``spl_expert_action``: DUET's "spl" rule: among the candidate nodes (the map's unvisited observed
nodes), the one minimising d(current, n) + d(n, goal); STOP (None) at the goal.
``ndtw_expert_action``: the "ndtw" rule for paths that are not shortest paths (RxR): the frontier node
c whose completed walk (walk so far, shortest path to c, shortest path from c to the reference's end)
has the highest nDTW to the reference; STOP at the reference's end.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from ..data.annotations import Episode
from ..data.graph import ScanGraph


def goal_indices(graph: ScanGraph, episode: Episode) -> list[int]:
    goals = episode.goals or [episode.path[-1]]
    return [graph.index[g] for g in goals]


def nearest_goal_distance(graph: ScanGraph, node: int, goals: list[int]) -> np.ndarray:
    """``d(node, nearest goal)`` (scalar) — or for an array of nodes, per node."""
    return graph.dist[np.atleast_1d(node)][:, goals].min(axis=1) if np.ndim(node) else graph.dist[node, goals].min()


def spl_expert_action(graph: ScanGraph, episode: Episode, node: int, frontier: Iterable[int]) -> int | None:
    """The frontier node minimising d(node, n) + d(n, goal); None (STOP) when ``node`` is a goal.

    With an empty frontier the next hop towards the nearest goal is returned.
    """
    goals = goal_indices(graph, episode)
    if node in goals:
        return None
    frontier = [int(n) for n in frontier if n != node]
    if not frontier:
        target = goals[int(np.argmin(graph.dist[node, goals]))]
        return graph.next_hop(node, target)
    cand = np.asarray(frontier)
    cost = graph.dist[node, cand] + graph.dist[cand][:, goals].min(axis=1)
    return int(cand[int(np.argmin(cost))])


def teacher_path_action(graph: ScanGraph, episode: Episode, node: int, step: int) -> int | None:
    """The reference path's node after ``node`` (teacher forcing); None at the path end.

    Off the path (possible after a forced move), falls back to the next hop towards the goal.
    """
    path = [graph.index[v] for v in episode.path]
    if step + 1 < len(path) and path[step] == node:
        return path[step + 1]
    if node == path[-1]:
        return None
    if node in path:
        k = path.index(node)
        return path[k + 1]
    return graph.next_hop(node, path[-1])


def ndtw_expert_action(
    graph: ScanGraph, episode: Episode, node: int, frontier: Iterable[int], history: list[int]
) -> int | None:
    """The frontier node maximising nDTW(history + path to it + path on to the end, reference); None at the end."""
    end = graph.index[episode.path[-1]]
    if node == end:
        return None
    frontier = [int(n) for n in frontier if n != node]
    if not frontier:
        return graph.next_hop(node, end)
    reference = [graph.index[vp] for vp in episode.path]
    scores = [
        graph.ndtw(list(history) + graph.path_idx(node, c)[1:] + graph.path_idx(c, end)[1:], reference)
        for c in frontier
    ]
    return frontier[int(np.argmax(scores))]


EXPERTS = ("spl", "ndtw", "path")


class ExpertPolicy:
    """Expert actions for a batch; ``kind`` is "spl" or "ndtw" (DUET's rules) or "path" (teacher forcing)."""

    def __init__(self, kind: str = "spl"):
        if kind not in EXPERTS:
            raise ValueError(f"unknown expert {kind!r} ({', '.join(EXPERTS)})")
        self.kind = kind

    def __call__(
        self,
        graph: ScanGraph,
        episode: Episode,
        node: int,
        step: int,
        frontier: Iterable[int],
        history: list[int] | None = None,
    ):
        """``history``: the graph nodes of the walk so far (the ndtw rule needs it)."""
        if self.kind == "path":
            return teacher_path_action(graph, episode, node, step)
        if self.kind == "ndtw":
            return ndtw_expert_action(graph, episode, node, frontier, history or [node])
        return spl_expert_action(graph, episode, node, frontier)
