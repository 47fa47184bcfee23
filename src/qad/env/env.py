"""NavEnv: batched navigation on connectivity graphs with per-viewpoint features (no simulator).

An action is ``None`` (STOP) or a target viewpoint: a neighbour, or any viewpoint the agent has
observed, reached along the graph's shortest path; every hop is recorded in the trajectory. Each action
counts one decision step.

Where the agent looks (``HEADING_RULES``), which every relative angle the model reads depends on:
- ``exact``: the episode's heading at the start, elevation 0; after each hop the exact direction of travel,
  elevation 0;
- ``simulator``: as the Matterport3D simulator with discretised views puts it and DUET-style code moves it: the
  start heading snapped to the 30-degree grid (``geometry.snap_heading``), elevation 0; after each hop the heading
  and elevation of the view the hop's viewpoint was a candidate in (its ``view_index`` from the node before).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..data.annotations import Episode
from ..data.augment import store_for
from ..data.features import ObjectFeatures
from ..data.geometry import HEADING_RULES, snap_heading, view_angles
from ..data.graph import GraphStore, ScanGraph
from ..errors import ConfigError

_TWO_PI = 2.0 * math.pi


def _wrap(angle: float) -> float:
    """A scalar angle in (-pi, pi] (the env's hot path; geometry.wrap_angle is the array version)."""
    out = (angle + math.pi) % _TWO_PI - math.pi
    return math.pi if out == -math.pi else out


@dataclass(frozen=True)
class CandidateObs:
    """A navigable neighbour as seen by the agent: angles relative to its heading (radians)."""

    viewpoint: str
    index: int
    view_index: int
    rel_heading: float
    rel_elevation: float
    distance: float


@dataclass
class Observation:
    """What one agent sees at its current viewpoint. ``view_feats`` is ``[36, D]`` (None without features)."""

    instr_id: str
    scan: str
    viewpoint: str
    index: int
    heading: float
    elevation: float
    position: np.ndarray
    view_feats: np.ndarray | None
    candidates: list[CandidateObs]
    step: int
    done: bool
    objects: ObjectFeatures | None = None  # ObjectFeatures around the viewpoint (goal-oriented tasks), else None


@dataclass
class AgentState:
    episode: Episode
    graph: ScanGraph
    node: int
    heading: float
    elevation: float = 0.0
    step: int = 0
    done: bool = False
    stopped: bool = False
    trajectory: list[list] = field(default_factory=list)
    visited: list[int] = field(default_factory=list)
    features: Any = None  # the view features this agent reads (one of an augmentation's files)


class NavEnv:
    """Batched environment: ``reset(episodes)``, ``observe()``, ``step(targets)``.

    ``features`` is anything with ``get(scan, viewpoint) -> [36, D]`` (a FeatureStore) or None;
    ``objects`` an ObjectFeatureStore for goal-oriented tasks (objects join the observation); ``heading_rule``
    one of ``HEADING_RULES`` (the module's docstring; default the simulator's, a model's own through
    ``agent.envs.env_for``).
    """

    def __init__(
        self, graphs: GraphStore, features=None, max_steps: int = 15, objects=None, heading_rule: str = "simulator"
    ):
        if heading_rule not in HEADING_RULES:
            raise ConfigError(f"heading rule {heading_rule!r}: choose from {', '.join(HEADING_RULES)}")
        self.heading_rule = heading_rule
        self.graphs = graphs
        self.features = features
        self.objects = objects
        self.max_steps = max_steps
        self.agents: list[AgentState] = []

    def __len__(self) -> int:
        return len(self.agents)

    def reset(self, episodes: list[Episode]) -> list[Observation]:
        self.agents = []
        for ep in episodes:
            graph = self.graphs[ep.scan]
            node = graph.idx(ep.start)
            heading = float(ep.heading) % _TWO_PI
            agent = AgentState(
                ep,
                graph,
                node,
                snap_heading(heading) if self.heading_rule == "simulator" else heading,
                features=store_for(self.features, ep) if self.features is not None else None,
            )
            agent.trajectory.append([ep.start, agent.heading, 0.0])
            agent.visited.append(node)
            self.agents.append(agent)
        return self.observe()

    def observe(self) -> list[Observation]:
        return [self._observe(a) for a in self.agents]

    def _observe(self, a: AgentState) -> Observation:
        g = a.graph
        cands = [
            CandidateObs(
                c.viewpoint,
                g.index[c.viewpoint],
                c.view_index,
                _wrap(c.heading - a.heading),
                c.elevation - a.elevation,
                c.distance,
            )
            for c in g.candidates_idx(a.node)
        ]
        vp = g.viewpoints[a.node]
        feats = a.features.get(a.episode.scan, vp) if a.features is not None else None
        objs = self.objects.get(a.episode.scan, vp) if self.objects is not None else None
        return Observation(
            a.episode.instr_id,
            a.episode.scan,
            vp,
            a.node,
            a.heading,
            a.elevation,
            g.positions[a.node],
            feats,
            cands,
            a.step,
            a.done,
            objs,
        )

    def step(self, targets: Sequence[str | int | None]) -> list[Observation]:
        """Apply one action per agent (ignored for finished agents); return new observations.

        A target is None (STOP), a viewpoint id or a node index of the agent's scan.
        """
        if len(targets) != len(self.agents):
            raise ValueError(f"got {len(targets)} actions for {len(self.agents)} agents")
        for a, target in zip(self.agents, targets):
            if a.done:
                continue
            if target is None:
                a.done = a.stopped = True
                continue
            dest = a.graph.idx(target) if isinstance(target, str) else int(target)
            self._move(a, dest)
            a.step += 1
            if a.step >= self.max_steps:
                a.done = True
        return self.observe()

    def _move(self, a: AgentState, dest: int) -> None:
        g = a.graph
        path = g.path_idx(a.node, dest)
        for prev, nxt in zip(path, path[1:]):
            if self.heading_rule == "simulator":
                view = next(c.view_index for c in g.candidates_idx(prev) if g.index[c.viewpoint] == nxt)
                heading, elevation = view_angles(view)
                a.heading, a.elevation = float(heading), float(elevation)
            else:
                dx, dy = g.positions[nxt, 0] - g.positions[prev, 0], g.positions[nxt, 1] - g.positions[prev, 1]
                a.heading = math.atan2(dx, dy) % _TWO_PI
            a.trajectory.append([g.viewpoints[nxt], a.heading, a.elevation])
        a.node = dest
        a.visited.append(dest)

    def teleport_walk(self, b: int, dest: int) -> None:
        """Walk agent ``b`` to ``dest`` after the episode ended (e.g. to its best stop node); TL counts it."""
        a = self.agents[b]
        if dest != a.node:
            self._move(a, dest)

    def trajectories(self) -> list[dict]:
        """Predictions in the submission format."""
        return [{"instr_id": a.episode.instr_id, "trajectory": [list(t) for t in a.trajectory]} for a in self.agents]

    @property
    def all_done(self) -> bool:
        return all(a.done for a in self.agents)
