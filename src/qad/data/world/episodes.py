"""Episodes of the built-in world: start/goal sampling on a house's graph and what each route passes.

R2R, REVERIE and SOON paths are shortest paths; RxR paths go through a waypoint (not shortest).
R2R goals are spread so that the start predicts them as little as the house allows. A start's goal
distribution is the sampler's side of a game against an instruction-blind agent that picks one stop:
from a prior in which every 3 m neighbourhood at the right distance is about equally likely (a goal's
weight is one over the eligible goals within the success radius of it), multiplicative weights take
chance away from the goals that the agent's best stop covers, round after round, and the rounds'
average is kept (``Scene.goal_weights``). Paths start only where the spread is widest
(``Scene.blind_bounds``: the success of the best stop an agent could choose knowing the house and the
goal distribution but not the instruction).
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import heading_elevation, wrap_angle
from ..graph import ScanGraph
from . import vocab
from .language import Leg, Route, Stop, Target, side_word, turn_word
from .layout import STAIRS, House

R2R_HOPS, R2R_METRES = (3, 6), (5.0, 20.0)  # edges (4-7 nodes) and path length of R2R/REVERIE
SOON_HOPS, SOON_METRES = (4, 8), (6.0, 25.0)
RXR_NODES = (7, 14)
LANDMARK_RANGE = 1.8  # metres from a path node to an object it passes
STOP_RANGE = 2.0
SUCCESS_M = 3.0  # the evaluators' success radius, along the graph
START_ROOM_WEIGHT = 0.25  # a goal in the start's own room is this much less likely
GOAL_GAME_ROUNDS, GOAL_GAME_RATE = 300, 0.3  # multiplicative-weights rounds against the best blind stop
NOT_TARGETS = frozenset({"doorway", "stair", "light"})


class Scene:
    """A house with its loaded graph (whose nodes are the house's included viewpoints, in order) and
    the per-viewpoint boxes; ``hops [N, N]`` counts the edges of each shortest path."""

    def __init__(self, house: House, graph: ScanGraph, boxes: dict[int, dict[str, dict]]):
        n = len(graph)
        if graph.viewpoints != house.vp_ids[:n]:
            raise RuntimeError(f"{house.scan}: graph and house disagree on viewpoint order")
        self.house, self.graph, self.n = house, graph, n
        self.seen_from: dict[int, list[int]] = {}
        self.near: list[list[int]] = []
        for i in range(n):
            objs = [int(o) for o in boxes.get(i, {})]
            for o in objs:
                self.seen_from.setdefault(o, []).append(i)
            d = {o: float(np.linalg.norm(house.things[o].pos[:2] - house.pos[i, :2])) for o in objs}
            self.near.append(sorted((o for o in objs if d[o] <= STOP_RANGE), key=lambda o: (d[o], o)))
        self.hops = np.zeros((n, n), dtype=np.int64)
        for s in range(n):
            for j in np.argsort(graph.dist[s], kind="stable")[1:]:
                if np.isfinite(graph.dist[s, j]):
                    self.hops[s, j] = self.hops[s, graph.pred[s, j]] + 1

    def kind(self, node: int) -> str:
        return self.house.rooms[self.house.region[node]].kind

    def path_metres(self, path: list[int]) -> float:
        p = self.house.pos[path]
        return float(np.linalg.norm(p[1:] - p[:-1], axis=1).sum())

    # ------------------------------------------------------------------ route descriptions
    def _salient(self, node: int, within: float, skip=()) -> list[int]:
        things = self.house.things
        return [
            o
            for o in self.near[node]
            if things[o].name not in vocab.PLAIN_NAMES
            and things[o].name not in NOT_TARGETS
            and things[o].name not in skip
            and np.linalg.norm(things[o].pos[:2] - self.house.pos[node, :2]) <= within
        ]

    def route(self, path: list[int], heading: float) -> Route:
        """What a path does: start turn, legs per room with turns and landmarks, and the stop."""
        house, pos = self.house, self.house.pos
        h = heading_elevation(pos[path[1:]] - pos[path[:-1]])[0]
        turns: list = [None] + [float(wrap_angle(h[k] - h[k - 1])) for k in range(1, len(h))]  # at path[k]
        regions = [int(house.region[v]) for v in path]
        stop = self._stop(path[-1])
        legs: list[Leg] = []
        k = 0
        while k < len(path):
            end = k
            while end + 1 < len(path) and regions[end + 1] == regions[k]:
                end += 1
            kind = self.kind(path[k])
            leg = Leg(kind, steps=end - k, again=bool(legs) and legs[-1].room == kind)
            if kind == STAIRS:
                rise = house.level[path[end]] - house.level[path[k]]
                leg.stairs = "up" if rise > 0 else "down" if rise < 0 else None
            if k > 1:  # the step in is the move path[k-1] -> path[k], turned at path[k-1]
                leg.enter_turn = turn_word(turns[k - 1])
            # turns inside the room, up to the last node's, unless that one is the next room's step in
            last = end if end + 1 == len(path) else end - 1
            inner = [(abs(turns[p]), p) for p in range(max(k, 1), min(last + 1, len(h)))]
            if inner and max(inner)[0] >= math.radians(60):  # slight bends inside a room go untold
                leg.turn = turn_word(turns[max(inner)[1]])
            for p in range(k, min(end + 1, len(path) - 1)):
                for o in self._salient(path[p], LANDMARK_RANGE, skip={stop.name}):
                    bearing = heading_elevation(house.things[o].pos - pos[path[p]])[0]
                    side = side_word(float(wrap_angle(bearing - h[p])))
                    name = house.things[o].name
                    if side and all(name != n for n, _ in leg.landmarks):
                        leg.landmarks.append((name, side))
                        break
            legs.append(leg)
            k = end + 1
        orient = turn_word(float(wrap_angle(h[0] - heading)), start=True)
        start = path[0]
        ahead = []
        for o in self._salient(start, 3.0):
            bearing = heading_elevation(house.things[o].pos - pos[start])[0]
            if abs(float(wrap_angle(bearing - heading))) < math.radians(35):
                ahead.append(house.things[o].name)
        return Route(orient, legs, stop, ahead)

    def _stop(self, node: int) -> Stop:
        house = self.house
        kind = self.kind(node)
        if kind == STAIRS:
            lvl = house.level[node]
            return Stop("stairs", kind, "mid" if lvl == 0.5 else "top" if lvl > 0 else "bottom")
        rooms = house.rooms_of[node]
        if len(rooms) == 2 and (node % 3 == 0 or not self._salient(node, STOP_RANGE)):
            other = [r for r in rooms if house.rooms[r].kind not in ("hallway", STAIRS)]
            return Stop("doorway", house.rooms[(other or list(rooms))[0]].kind)
        salient = self._salient(node, STOP_RANGE)
        if salient:
            return Stop("object", kind, house.things[salient[0]].name)
        return Stop("room", kind)

    def target(self, oid: int) -> Target:
        """How a REVERIE/SOON instruction tells object ``oid`` and its room apart from the rest."""
        house = self.house
        thing = house.things[oid]
        room = house.rooms[thing.rooms[0]]
        names = {
            r.rid: [
                t.name
                for t in house.things
                if t.rooms == (r.rid,) and t.name not in vocab.PLAIN_NAMES and t.name not in NOT_TARGETS
            ]
            for r in house.rooms
        }
        neighbours = {
            r.rid: sorted(
                {house.rooms[d.b if d.a == r.rid else d.a].kind for d in house.doors if r.rid in (d.a, d.b)} - {r.kind}
            )
            for r in house.rooms
        }
        twins = [r for r in house.rooms if r.kind == room.kind and r.rid != room.rid]
        phrase = ""
        if twins and not (house.floors == 2 and all(r.floor != room.floor for r in twins)):
            unique = [n for n in names[room.rid] if all(n not in names[r.rid] for r in twins) and n != thing.name]
            beside = [k for k in neighbours[room.rid] if all(k not in neighbours[r.rid] for r in twins)]
            if unique:
                phrase = f" with the {unique[0].replace('#', ' ')}"
            elif beside:
                phrase = f" next to the {vocab.ROOM_WORDS.get(beside[0], (beside[0],))[0]}"
        near = None
        if thing.anchor is None:
            others = [
                t
                for t in house.things
                if t.rooms == thing.rooms
                and t.name != thing.name
                and t.name not in vocab.PLAIN_NAMES
                and t.name not in NOT_TARGETS
            ]
            if others:
                near = min(others, key=lambda t: (float(np.linalg.norm(t.pos - thing.pos)), t.oid)).name
        anchor = house.things[thing.anchor].name if thing.anchor is not None else None
        return Target(
            thing.name,
            room.kind,
            phrase,
            room.floor if house.floors == 2 else None,
            thing.relation,
            anchor,
            list(dict.fromkeys(names[room.rid])),
            neighbours[room.rid],
            near,
        )

    # ------------------------------------------------------------------ sampling
    def eligible(self, hops, metres) -> np.ndarray:
        """``[N, N]`` bool: the shortest path from row to column has ``hops`` edges and ``metres`` length."""
        d = self.graph.dist
        return np.isfinite(d) & (d >= metres[0]) & (d <= metres[1]) & (self.hops >= hops[0]) & (self.hops <= hops[1])

    def goal_weights(self, start: int, ok: np.ndarray, rounds: int = GOAL_GAME_ROUNDS) -> tuple[np.ndarray, np.ndarray]:
        """The eligible goals ``[G]`` from ``start`` (``ok``: ``eligible``'s matrix) and their probabilities
        ``[G]``. The prior weighs a goal one over the number of eligible goals within the success radius
        of it, times ``START_ROOM_WEIGHT`` in the start's own room; then each of ``rounds`` rounds finds the
        stop that covers the most probability and scales the goals within its radius by
        ``exp(-GOAL_GAME_RATE)`` (one round: the prior itself, world version 3's weights); the result is
        the average of the rounds' distributions, an approximate minimax strategy against a blind agent's
        single stop that still gives every goal some chance."""
        goals = np.flatnonzero(ok[start])
        if not len(goals):
            return goals, np.zeros(0)
        crowd = (self.graph.dist[np.ix_(goals, goals)] < SUCCESS_M).sum(axis=1)
        own_room = self.house.region[goals] == self.house.region[start]
        log_w = np.log(np.where(own_room, START_ROOM_WEIGHT, 1.0) / crowd)
        covers = (self.graph.dist[:, goals] < SUCCESS_M).astype(np.float64)  # [N stops, G goals]
        mean = np.zeros(len(goals))
        for _ in range(rounds):
            w = np.exp(log_w - log_w.max())
            w /= w.sum()
            mean += w
            log_w -= GOAL_GAME_RATE * covers[int(np.argmax(covers @ w))]
        return goals, mean / mean.sum()

    def goal_distributions(self, ok: np.ndarray, rounds: int = GOAL_GAME_ROUNDS) -> list[tuple[np.ndarray, np.ndarray]]:
        """``goal_weights`` of every start, in node order."""
        return [self.goal_weights(s, ok, rounds) for s in range(self.n)]

    def blind_bounds(self, ok: np.ndarray, dists: list | None = None) -> np.ndarray:
        """``[N]``: per start, the probability that the best single stop, chosen knowing the house and the
        goal distribution (``dists``: ``goal_distributions(ok)``, computed when not given) but not the
        instruction, lies within the success radius of the goal (NaN where no goal is eligible): an upper
        bound on any instruction-blind agent from that start."""
        near = self.graph.dist < SUCCESS_M
        bounds = np.full(self.n, np.nan)
        for s, (goals, p) in enumerate(dists if dists is not None else self.goal_distributions(ok)):
            if len(goals):
                bounds[s] = float((near[:, goals] @ p).max())
        return bounds

    @staticmethod
    def r2r_starts(bounds: np.ndarray) -> np.ndarray:
        """The starts of R2R paths, given ``blind_bounds``: the half of the viewpoints with eligible goals
        whose blind bound is lowest (at most the median)."""
        has = np.isfinite(bounds)
        return np.flatnonzero(has & (bounds <= np.median(bounds[has])))

    def sample_r2r(self, rng: np.random.Generator, n: int, used: set) -> list[list[int]]:
        """``n`` shortest paths of 4-7 nodes and 5-20 m from ``r2r_starts``, goals drawn by ``goal_weights``
        (a start's goals already in ``used`` are left out)."""
        ok = self.eligible(R2R_HOPS, R2R_METRES)
        dists = self.goal_distributions(ok)
        starts = self.r2r_starts(self.blind_bounds(ok, dists))
        out: list = []
        tries = 0
        while len(out) < n and tries < 60 * n and len(starts):
            tries += 1
            s = int(starts[int(rng.integers(len(starts)))])
            goals, p = dists[s]
            fresh = np.array([(s, int(g)) not in used for g in goals], dtype=bool)
            if not fresh.any():
                continue
            p = p * fresh
            g = int(goals[int(rng.choice(len(goals), p=p / p.sum()))])
            used.add((s, g))
            out.append(self.graph.path_idx(s, g))
        return out

    def targets(self) -> dict[int, list[int]]:
        """Candidate target objects by room: boxed from some viewpoint, not doorways/stairs/lights."""
        by_room: dict[int, list[int]] = {}
        for oid in sorted(self.seen_from):
            thing = self.house.things[oid]
            if thing.name not in NOT_TARGETS and len(thing.rooms) == 1:
                by_room.setdefault(thing.rooms[0], []).append(oid)
        return by_room

    def goal_viewpoint(self, oid: int) -> int:
        """The viewpoint nearest the object among those that box it."""
        thing = self.house.things[oid]
        return min(self.seen_from[oid], key=lambda i: (float(np.linalg.norm(self.house.pos[i] - thing.pos)), i))

    def sample_object_goals(
        self, rng: np.random.Generator, n: int, used: set, hops, metres
    ) -> list[tuple[list[int], int]]:
        """``n`` (shortest path, target object) pairs: the path ends at the viewpoint nearest the object,
        and the object is not boxed from the start."""
        by_room = self.targets()
        rooms = sorted(by_room)
        ok = self.eligible(hops, metres)
        out: list = []
        tries = 0
        while len(out) < n and tries < 60 * n and rooms:
            tries += 1
            oid = int(rng.choice(by_room[rooms[int(rng.integers(len(rooms)))]]))
            g = self.goal_viewpoint(oid)
            seen = set(self.seen_from[oid])
            starts = [int(s) for s in np.flatnonzero(ok[:, g]) if int(s) not in seen and (int(s), oid) not in used]
            if not starts:
                continue
            s = starts[int(rng.integers(len(starts)))]
            used.add((s, oid))
            out.append((self.graph.path_idx(s, g), oid))
        return out

    def sample_rxr(self, rng: np.random.Generator, n: int, used: set) -> list[list[int]]:
        """``n`` paths start -> waypoint -> goal with no repeated node, 7-14 nodes, at least 25% longer
        than the shortest path to the goal."""
        out: list = []
        tries = 0
        while len(out) < n and tries < 200 * n:
            tries += 1
            s, w = int(rng.integers(self.n)), int(rng.integers(self.n))
            if not 2 <= self.hops[s, w] <= 7:
                continue
            ends = np.flatnonzero((self.hops[w] >= 2) & (self.hops[w] <= 7))
            if not len(ends):
                continue
            g = int(rng.choice(ends))
            path = self.graph.path_idx(s, w) + self.graph.path_idx(w, g)[1:]
            if (s, g) in used or len(set(path)) != len(path) or not RXR_NODES[0] <= len(path) <= RXR_NODES[1]:
                continue
            if self.graph.dist[s, g] < 4.0 or self.path_metres(path) < 1.25 * self.graph.dist[s, g]:
                continue
            used.add((s, g))
            out.append(path)
        return out
