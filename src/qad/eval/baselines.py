"""Reference agents that need no model, writing the submission format.

- ``shortest``: the graph's shortest path from the start to the nearest goal (an oracle; on
  REVERIE/SOON it also predicts the target object).
- ``random``: a random walk of a uniformly drawn number of moves in 3..7; each move goes to a
  uniformly chosen neighbour, excluding the viewpoint just left unless it is the only one. It is
  seeded per episode from ``(seed, instr_id)``, so a subset of a split gets the same walks.
- ``stop``: stays at the start.
- ``reference``: walks the annotated reference path and names the target object (the scorer's own ceiling: under
  REVERIE's official protocol it is below 100 SPL where the reference is not a shortest path).
- ``oracle-random-object``: the shortest route, then a uniformly drawn object among those boxed
  around the goal viewpoint (REVERIE/SOON: navigation solved, grounding at chance).

On goal-oriented data (an object index given), ``random`` and ``stop`` also name a uniformly drawn
object around their stop viewpoint, so RGS has its chance level.

Each trajectory begins with ``[start, episode.heading, 0]``; every move adds ``[viewpoint,
heading of travel, 0]``.
"""

from __future__ import annotations

import random
from typing import TYPE_CHECKING, Callable, Mapping

import numpy as np

from ..data.geometry import heading_elevation
from ..errors import ConfigError

if TYPE_CHECKING:
    from ..data.annotations import Episode
    from ..data.graph import GraphStore, ScanGraph

AGENTS = ("shortest", "random", "stop", "oracle-random-object", "reference")
RANDOM_MOVES = (3, 7)


def shortest_route(graph: ScanGraph, episode: Episode) -> list[str]:
    """Shortest path start -> nearest goal (ties: the first goal listed), both ends included."""
    if not episode.goals:
        raise ConfigError(f"episode {episode.instr_id} has no goal: the shortest agent needs goals (a test split?)")
    goal = min(episode.goals, key=lambda g: graph.distance(episode.start, g))
    return graph.path(episode.start, goal)


def random_route(graph: ScanGraph, episode: Episode, seed: int) -> list[str]:
    rng = random.Random(f"{seed}/{episode.instr_id}")
    route = [graph.idx(episode.start)]
    for _ in range(rng.randint(*RANDOM_MOVES)):
        options = graph.adjacency[route[-1]]
        if len(route) > 1 and len(options) > 1:
            options = [j for j in options if j != route[-2]]
        if not options:
            break
        route.append(rng.choice(options))
    return [graph.viewpoints[i] for i in route]


def route_trajectory(graph: ScanGraph, route: list[str], start_heading: float) -> list[list]:
    """``[[viewpoint, heading, elevation], ...]``: start heading first, then the direction of travel."""
    idx = [graph.idx(vp) for vp in route]
    headings, _ = heading_elevation(graph.positions[idx[1:]] - graph.positions[idx[:-1]])
    steps = [[route[0], float(start_heading), 0.0]]
    steps += [[vp, float(h), 0.0] for vp, h in zip(route[1:], np.atleast_1d(headings))]
    return steps


def baseline_prediction(
    agent: str,
    graph: ScanGraph,
    episode: Episode,
    seed: int = 0,
    objects_at: Callable[[str, str], list[str]] | None = None,
) -> dict:
    """One submission record of ``agent`` on ``episode``; ``objects_at(scan, viewpoint)`` lists the
    object ids around a viewpoint (goal-oriented data)."""
    if agent in ("shortest", "oracle-random-object"):
        route = shortest_route(graph, episode)
    elif agent == "random":
        route = random_route(graph, episode, seed)
    elif agent == "stop":
        route = [episode.start]
    elif agent == "reference":
        route = list(episode.path)
    else:
        raise ConfigError(f"unknown baseline agent {agent!r}; choose from {', '.join(AGENTS)}")
    record: dict = {"instr_id": episode.instr_id, "trajectory": route_trajectory(graph, route, episode.heading)}
    if episode.obj_id is None:
        return record
    if agent in ("shortest", "reference"):
        record["pred_objid"] = episode.obj_id
    elif objects_at is not None:
        around = sorted(objects_at(episode.scan, route[-1]))
        rng = random.Random(f"{seed}/{episode.instr_id}/object")
        record["pred_objid"] = rng.choice(around) if around else None
    return record


def run_baseline(
    agent: str,
    graphs: Mapping[str, ScanGraph] | GraphStore,
    episodes: list[Episode],
    seed: int = 0,
    objects_at: Callable[[str, str], list[str]] | None = None,
) -> list[dict]:
    """Submission records of ``agent`` for every episode, in episode order."""
    if agent == "oracle-random-object" and objects_at is None:
        raise ConfigError("the oracle-random-object agent needs object boxes (a REVERIE/SOON dataset)")
    return [baseline_prediction(agent, graphs[ep.scan], ep, seed, objects_at) for ep in episodes]
