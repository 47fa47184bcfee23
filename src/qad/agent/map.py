"""The topological map of each agent, kept outside the model, and the batched tensors built from it.

Per agent the map holds the graph nodes it has visited or observed (in order of discovery), their
step ids, and the node embeddings: a visited node is the mean of its encoded views (rewritten on each
visit), an observed unvisited node the running mean of the candidate embeddings that saw it. Distances
between map nodes are the scan graph's shortest-path distances.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..data.geometry import NUM_VIEWS, angle_feature, heading_elevation, view_angles
from ..data.graph import ScanGraph
from ..env.env import Observation

MAX_DIST = 30.0
MAX_HOPS = 10.0
LOC_DIM = 7  # [sin h, cos h, sin e, cos e] + box [h/H, w/W, area] (ones for views)


def relative_positions(graph: ScanGraph, cur: int, nodes, heading: float, elevation: float = 0.0) -> np.ndarray:
    """DUET's 7-d position of ``nodes`` relative to node ``cur`` and the agent's heading: ``[n, 7]``.

    ``[sin h, cos h, sin e, cos e, euclid / 30, graph distance / 30, hops / 10]``.
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    if nodes.size == 0:
        return np.zeros((0, 7), dtype=np.float32)
    h, e, same, scaled = _geometry_from(graph, cur)
    h, e, same = h[nodes], e[nodes], same[nodes]
    h = np.where(same, heading, h)
    e = np.where(same, elevation, e)
    return np.concatenate([angle_feature(h - heading, e - elevation), scaled[nodes]], axis=-1)


def _geometry_from(graph: ScanGraph, cur: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What ``relative_positions`` reads of node ``cur`` to every node of ``graph``, computed once per (graph,
    node): absolute heading and elevation ``[N]``, same-position flags ``[N]`` and ``[N, 3]`` float32 of euclidean
    distance / 30, graph distance / 30, hops / 10."""
    cache = graph.__dict__.setdefault("_geometry_from", {})
    rows = cache.get(cur)
    if rows is None:
        delta = graph.positions - graph.positions[cur]
        h, e = heading_elevation(delta)
        norm = np.linalg.norm(delta, axis=-1)
        scaled = np.stack([norm / MAX_DIST, graph.dist[cur] / MAX_DIST, graph.hops[cur] / MAX_HOPS], -1)
        rows = cache[cur] = (h, e, norm < 1e-6, scaled.astype(np.float32))
    return rows


@dataclass
class TopoMap:
    """One agent's map; ``nodes`` are graph indices in order of discovery."""

    graph: ScanGraph
    start: int
    nodes: list[int] = field(default_factory=list)
    step_ids: dict[int, int] = field(default_factory=dict)
    visited: set[int] = field(default_factory=set)
    visited_embed: dict[int, torch.Tensor] = field(default_factory=dict)
    seen_sum: dict[int, torch.Tensor] = field(default_factory=dict)
    seen_count: dict[int, int] = field(default_factory=dict)
    stop_probs: dict[int, float] = field(default_factory=dict)

    def _add(self, node: int) -> None:
        if node not in self.step_ids:
            self.step_ids[node] = 0
            self.nodes.append(node)

    def update(
        self, node: int, step: int, view_embed: torch.Tensor, cand_nodes: list[int], cand_embeds: torch.Tensor
    ) -> None:
        """Record a visit at ``step``: ``view_embed [d]`` (mean of views), ``cand_embeds [n_cand, d]``."""
        self._add(node)
        self.visited.add(node)
        self.step_ids[node] = step + 1
        self.visited_embed[node] = view_embed
        for c, emb in zip(cand_nodes, cand_embeds):
            self._add(c)
            if c not in self.visited:
                self.seen_sum[c] = self.seen_sum[c] + emb if c in self.seen_sum else emb
                self.seen_count[c] = self.seen_count.get(c, 0) + 1

    def embedding(self, node: int) -> torch.Tensor:
        if node in self.visited:
            return self.visited_embed[node]
        return self.seen_sum[node] / self.seen_count[node]

    def frontier(self) -> list[int]:
        return [n for n in self.nodes if n not in self.visited]


@dataclass
class PanoBatch:
    """Panorama tokens of one step: candidates first, then the other views, then objects.

    ``feats [B,V,D]``, ``loc [B,V,7]``, ``nav_types [B,V]`` (0 view, 1 candidate, 2 object), ``mask [B,V]``,
    ``cand_nodes`` the graph node of each agent's candidate tokens, ``n_views`` the number of view tokens
    (candidates + other views), ``obj_ids`` the object id of each object token (they follow the views).
    """

    feats: torch.Tensor
    loc: torch.Tensor
    nav_types: torch.Tensor
    mask: torch.Tensor
    cand_nodes: list[list[int]]
    n_views: list[int]
    obj_ids: list[list[str]]


IMAGE_W, IMAGE_H = 640.0, 480.0


def _to(x: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(x).to(device)


def _view_feats(o: Observation) -> np.ndarray:
    assert o.view_feats is not None  # an env with features (the policy's) always gives them
    return o.view_feats


def _object_tokens(o: Observation, width: int):
    """Object tokens of one observation: feats ``[n, width]`` (zero-padded), loc ``[n, 7]``, ids."""
    objs = o.objects
    if objs is None or not len(objs.obj_ids):
        return np.zeros((0, width), np.float32), np.zeros((0, LOC_DIM), np.float32), []
    feats = np.zeros((len(objs.obj_ids), width), np.float32)
    feats[:, : objs.feats.shape[1]] = objs.feats
    ang = angle_feature(objs.directions[:, 0] - o.heading, objs.directions[:, 1] - o.elevation).reshape(-1, 4)
    w, h = objs.sizes[:, 0] / IMAGE_W, objs.sizes[:, 1] / IMAGE_H
    box = np.stack([h, w, h * w], axis=1).astype(np.float32)
    return feats, np.concatenate([ang, box], axis=1), list(objs.obj_ids)


def pano_batch(obs: list[Observation], device="cpu", feat_dim: int | None = None) -> PanoBatch:
    """Build the panorama tokens of a batch of observations; ``feat_dim`` pads feature rows to a width."""
    view_h, view_e = view_angles(np.arange(NUM_VIEWS))
    width = feat_dim or _view_feats(obs[0]).shape[1]
    rows = []
    for o in obs:
        cand_views = [c.view_index for c in o.candidates]
        used = set(cand_views)
        others = [v for v in range(NUM_VIEWS) if v not in used]
        views = _view_feats(o)[cand_views + others]
        ang = np.concatenate(
            [
                angle_feature([c.rel_heading for c in o.candidates], [c.rel_elevation for c in o.candidates]).reshape(
                    -1, 4
                ),
                angle_feature(view_h[others] - o.heading, view_e[others] - o.elevation).reshape(-1, 4),
            ]
        )
        obj_feats, obj_loc, obj_ids = _object_tokens(o, width)
        feats = np.zeros((len(views) + len(obj_ids), width), np.float32)
        feats[: len(views), : views.shape[1]] = views
        feats[len(views) :] = obj_feats
        loc = np.concatenate([ang, np.ones((len(ang), 3), np.float32)], axis=1)
        loc = np.concatenate([loc, obj_loc]) if obj_ids else loc
        types = np.array([1] * len(cand_views) + [0] * len(others) + [2] * len(obj_ids), dtype=np.int64)
        rows.append((feats, loc, types, [c.index for c in o.candidates], len(views), obj_ids))
    V = max(len(r[2]) for r in rows)
    B = len(rows)
    feats = np.zeros((B, V, width), np.float32)
    loc = np.zeros((B, V, LOC_DIM), np.float32)
    types = np.zeros((B, V), np.int64)
    mask = np.zeros((B, V), bool)
    for b, (f, lc, t, *_rest) in enumerate(rows):
        n = len(t)
        feats[b, :n], loc[b, :n], types[b, :n], mask[b, :n] = f, lc, t, True
    return PanoBatch(
        _to(feats, device),
        _to(loc, device),
        _to(types, device),
        _to(mask, device),
        [r[3] for r in rows],
        [r[4] for r in rows],
        [r[5] for r in rows],
    )


@dataclass
class GlobalBatch:
    """Global-branch tensors; row 0 of every map is [STOP]. ``nodes[b]`` maps rows 1.. to graph nodes."""

    embeds: torch.Tensor  # [B, N, d]
    mask: torch.Tensor  # [B, N]
    visited: torch.Tensor  # [B, N]
    step_ids: torch.Tensor  # [B, N]
    pos: torch.Tensor  # [B, N, 7]
    dists: torch.Tensor  # [B, N, N]
    nodes: list[list[int]]


def global_batch(
    maps: list[TopoMap], current: list[int], headings: list[float], d_model: int, device="cpu"
) -> GlobalBatch:
    B = len(maps)
    N = 1 + max(len(m.nodes) for m in maps)
    embeds = torch.zeros(B, N, d_model, device=device)
    mask = np.zeros((B, N), bool)
    visited = np.zeros((B, N), bool)
    step_ids = np.zeros((B, N), np.int64)
    pos = np.zeros((B, N, 7), np.float32)
    dists = np.zeros((B, N, N), np.float32)
    rows = []
    for b, m in enumerate(maps):
        n = len(m.nodes)
        mask[b, : n + 1] = True
        if n:
            rows.append((b, torch.stack([m.embedding(x) for x in m.nodes])))
            visited[b, 1 : n + 1] = [x in m.visited for x in m.nodes]
            step_ids[b, 1 : n + 1] = [m.step_ids[x] for x in m.nodes]
            pos[b, 1 : n + 1] = relative_positions(m.graph, current[b], m.nodes, headings[b])
            idx = np.asarray(m.nodes)
            dists[b, 1 : n + 1, 1 : n + 1] = m.graph.dist[np.ix_(idx, idx)]
    if rows:
        embeds = embeds.index_put(
            (
                torch.tensor([b for b, e in rows for _ in range(len(e))], device=device),
                torch.tensor([i + 1 for _, e in rows for i in range(len(e))], device=device),
            ),
            torch.cat([e for _, e in rows]),
        )
    return GlobalBatch(
        embeds,
        _to(mask, device),
        _to(visited, device),
        _to(step_ids, device),
        _to(pos, device),
        _to(dists, device),
        [list(m.nodes) for m in maps],
    )


def local_positions(maps: list[TopoMap], current: list[int], headings: list[float], pano: PanoBatch) -> torch.Tensor:
    """DUET's 14-d local position ``[B, V, 14]``: start rel. current (all tokens), candidate rel. current."""
    B, V = pano.mask.shape
    out = np.zeros((B, V, 14), np.float32)
    for b, m in enumerate(maps):
        out[b, : int(pano.mask[b].sum()), :7] = relative_positions(m.graph, current[b], [m.start], headings[b])
        cands = pano.cand_nodes[b]
        if cands:
            out[b, : len(cands), 7:] = relative_positions(m.graph, current[b], cands, headings[b])
    return torch.from_numpy(out).to(pano.mask.device)
