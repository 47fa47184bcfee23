"""The inference engine: whole greedy episodes of a navigator, as ``rollout(mode="argmax")`` runs them, faster.

What it changes against the training loop (``agent.rollout``), none of it a change of what is computed:
- the backend: ``torch`` (the navigator, eager, under ``inference_mode``), ``torchscript`` (frozen traced graphs,
  ``export.torchscript``: no eval-mode no-op module calls), ``onnxruntime`` / ``onnxruntime-int8`` (the ONNX export,
  ``export.onnx``; INT8 is dynamic quantisation, the one backend whose scores are not eager's);
- the map's tensors (``MapInputs``) are kept per batch and updated in place each step (the visited node's row and
  its candidates' rows; distances as nodes join), not rebuilt from every node's embedding;
- the panorama's heading-free parts (views reordered candidates first, token types) are computed once per
  viewpoint (``PanoramaTokens``), the angles per step.
Each tensor the model reads equals, element for element, what ``agent.map`` builds for the same state, so the
``torch`` backend takes eager's actions (tests/test_engine.py holds every backend to it).

``greedy_rollout`` has ``rollout``'s signature (``eval.rollouts.evaluate_split(runner=...)`` drives it); ``PhaseTimes``
splits a rollout's time into text / panorama / navigate / inputs (everything the agent does between the model's
calls: panorama tokens, map update, step inputs, the action) / env (reset and steps).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ..data.geometry import NUM_VIEWS, angle_feature, view_angles
from ..env.env import NavEnv, Observation
from ..errors import ConfigError
from .map import LOC_DIM, PanoBatch, TopoMap, pano_batch, relative_positions
from .rollout import RolloutResult, StepContext, _check_finite, _finish, _Grounding, encode_instructions

BACKENDS = ("torch", "torchscript", "onnxruntime", "onnxruntime-int8")
PHASES = ("text", "panorama", "navigate", "inputs", "env")
CAPACITY = 16  # map rows the buffers start with (they double as a map outgrows them)


@dataclass
class PhaseTimes:
    """Seconds per phase (``PHASES``) by ``clock`` (``time.process_time``: CPU time; ``time.perf_counter``: wall),
    the decisions taken (agent-steps) and the batch steps, summed over the rollouts it was given to."""

    clock: Callable[[], float] = time.process_time
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    decisions: int = 0
    steps: int = 0
    episodes: int = 0

    def total(self) -> float:
        return sum(self.seconds.values())


class _Ticks:
    """Charges the time since the last tick to a phase (no clock reads without a ``PhaseTimes``)."""

    def __init__(self, times: PhaseTimes | None):
        self.times = times
        self.last = times.clock() if times is not None else 0.0

    def __call__(self, phase: str) -> None:
        if self.times is not None:
            now = self.times.clock()
            self.times.seconds[phase] += now - self.last
            self.last = now


def _onnxruntime_or_refuse() -> None:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        raise ConfigError(
            "backend onnxruntime: the onnxruntime package is not installed (pip install onnxruntime, or "
            "choose --backend torch or torchscript)"
        ) from None


def check_backend(backend: str) -> None:
    """ConfigError for a backend not in ``BACKENDS``, or an onnxruntime one without the onnxruntime package."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend {backend!r}: one of {', '.join(BACKENDS)}")
    if backend.startswith("onnxruntime"):
        _onnxruntime_or_refuse()


def compile_backend(model, backend: str, threads: int | None = None, workdir: str | os.PathLike | None = None):
    """What runs ``model``'s three methods for ``backend`` (``BACKENDS``). ONNX backends export into ``workdir``
    (default a temporary folder, removed once the sessions hold the graphs)."""
    check_backend(backend)
    if backend == "torch":
        return model.eval()
    if backend == "torchscript":
        from ..export.torchscript import TorchScriptNavigator

        return TorchScriptNavigator(model)
    from ..export.onnx import OnnxNavigator, export_onnx, quantize_int8

    with contextlib.ExitStack() as stack:
        where = workdir if workdir is not None else stack.enter_context(tempfile.TemporaryDirectory())
        path = export_onnx(model, os.path.join(where, "onnx"), threads=threads)
        if backend == "onnxruntime-int8":
            path = quantize_int8(path)
        return OnnxNavigator(path, threads=threads)


class Engine:
    """A navigator compiled for ``backend``, for ``greedy_rollout`` (and ``evaluate_split(runner=greedy_rollout)``,
    which calls ``eval()`` / ``train(False)``)."""

    training = False

    def __init__(self, model, backend: str = "torch", threads: int | None = None, workdir=None):
        self.backend = backend
        self.config = model.config
        self.device = next(model.parameters()).device if backend == "torch" else torch.device("cpu")
        self.net = compile_backend(model, backend, threads, workdir)
        self.panorama = PanoramaTokens(self.config.feat_dim, self.device)

    def parameters(self):
        yield torch.empty(0, device=self.device)

    def eval(self) -> "Engine":
        return self

    def train(self, mode: bool = True) -> "Engine":
        if mode:
            raise ConfigError(f"an inference engine ({self.backend}) cannot be trained")
        return self


class PanoramaTokens:
    """``agent.map.pano_batch`` with each viewpoint's heading-free parts (views reordered candidates first, zero-
    padded to the feature width; token types; candidate nodes) computed once per (feature store, scan, viewpoint).
    Observations with objects go through ``pano_batch`` itself."""

    def __init__(self, width: int, device):
        self.width, self.device = width, device
        self.view_h, self.view_e = view_angles(np.arange(NUM_VIEWS))
        self.cache: dict[tuple, tuple] = {}

    def _static(self, o: Observation, store) -> tuple:
        key = (id(store), o.scan, o.viewpoint)
        hit = self.cache.get(key)
        if hit is None or hit[0] is not store:
            cand_views = [c.view_index for c in o.candidates]
            used = set(cand_views)
            others = np.array([v for v in range(NUM_VIEWS) if v not in used], dtype=np.int64)
            assert o.view_feats is not None  # an env with features (the policy's) always gives them
            views = o.view_feats[cand_views + others.tolist()]
            feats = np.zeros((len(views), self.width), np.float32)
            feats[:, : views.shape[1]] = views
            types = np.array([1] * len(cand_views) + [0] * len(others), dtype=np.int64)
            hit = self.cache[key] = (store, feats, types, others, [c.index for c in o.candidates])
        return hit

    def _loc(self, o: Observation, others: np.ndarray) -> np.ndarray:
        """``[n_views, 7]``: the angles of candidates then other views relative to the agent (one elementwise
        ``angle_feature`` call over both), and ones for the box."""
        heading = np.concatenate([[c.rel_heading for c in o.candidates], self.view_h[others] - o.heading])
        elevation = np.concatenate([[c.rel_elevation for c in o.candidates], self.view_e[others] - o.elevation])
        ang = angle_feature(heading, elevation).reshape(-1, 4)
        return np.concatenate([ang, np.ones((len(ang), 3), np.float32)], axis=1)

    def __call__(self, obs: list[Observation], stores: list) -> PanoBatch:
        if any(o.objects is not None for o in obs):
            return pano_batch(obs, device=self.device, feat_dim=self.width)
        static = [self._static(o, s) for o, s in zip(obs, stores)]
        locs = [self._loc(o, st[3]) for o, st in zip(obs, static)]
        sizes = [len(st[2]) for st in static]
        V, B = max(sizes), len(obs)
        feats = np.zeros((B, V, self.width), np.float32)
        loc = np.zeros((B, V, LOC_DIM), np.float32)
        types = np.zeros((B, V), np.int64)
        mask = np.zeros((B, V), bool)
        for b, (st, lc, n) in enumerate(zip(static, locs, sizes)):
            feats[b, :n], loc[b, :n], types[b, :n], mask[b, :n] = st[1], lc, st[2], True
        t = [torch.from_numpy(a).to(self.device) for a in (feats, loc, types, mask)]
        return PanoBatch(t[0], t[1], t[2], t[3], [st[4] for st in static], sizes, [[] for _ in obs])


class MapInputs:
    """The agents' maps (``TopoMap``s, updated as ``agent.rollout`` updates them) and the global branch's tensors,
    kept in buffers that grow with the maps: a step rewrites the rows of the node visited and of its candidates
    and appends the distances of nodes that joined; only the positions (relative to the current node and heading)
    are recomputed for every node."""

    def __init__(self, agents, d_model: int, device, capacity: int | None = None):
        capacity = capacity or CAPACITY
        self.maps = [TopoMap(a.graph, a.node) for a in agents]
        self.rows: list[dict[int, int]] = [{} for _ in agents]  # graph node -> map row (1..)
        self.device = device
        B = len(agents)
        self.embeds = torch.zeros(B, capacity, d_model, device=device)
        self.visited = np.zeros((B, capacity), bool)
        self.step_ids = np.zeros((B, capacity), np.int64)
        self.dists = np.zeros((B, capacity, capacity), np.float32)
        self.node_array = np.zeros((B, capacity), np.int64)

    def _grow(self, needed: int) -> None:
        cap = self.embeds.shape[1]
        if needed <= cap:
            return
        new = max(needed, 2 * cap)
        B, d = self.embeds.shape[0], self.embeds.shape[2]
        embeds = torch.zeros(B, new, d, device=self.device)
        embeds[:, :cap] = self.embeds
        self.embeds = embeds
        for name in ("visited", "step_ids", "node_array"):
            old = getattr(self, name)
            grown = np.zeros((B, new), old.dtype)
            grown[:, :cap] = old
            setattr(self, name, grown)
        dists = np.zeros((B, new, new), np.float32)
        dists[:, :cap, :cap] = self.dists
        self.dists = dists

    def update(self, b: int, o: Observation, view_embed: torch.Tensor, cands: list[int], cand_embeds) -> None:
        """``TopoMap.update`` of agent ``b`` at ``o``, then its changed rows written into the buffers."""
        m, rows = self.maps[b], self.rows[b]
        before = len(m.nodes)
        m.update(o.index, o.step, view_embed, cands, cand_embeds)
        n = len(m.nodes)
        if n > before:
            self._grow(n + 1)
            self.node_array[b, before:n] = m.nodes[before:n]
            dist = m.graph.dist
            idx = self.node_array[b, :n]
            for k in range(before, n):
                rows[m.nodes[k]] = k + 1
                self.dists[b, k + 1, 1 : n + 1] = dist[m.nodes[k], idx]
                self.dists[b, 1 : n + 1, k + 1] = dist[idx, m.nodes[k]]
        changed = [o.index, *[c for c in cands if c not in m.visited]]
        at = [rows[x] for x in changed]
        self.embeds[b, at] = torch.stack([m.embedding(x) for x in changed])
        self.visited[b, at] = [x in m.visited for x in changed]
        self.step_ids[b, at] = [m.step_ids[x] for x in changed]

    def nav_inputs(self, txt_embeds, txt_mask, view_embeds, pano: PanoBatch, obs: list[Observation]):
        """``NavInputs`` for the agents at ``obs`` (as ``agent.rollout.nav_inputs``) and each map's nodes of rows
        1.. (a copy)."""
        from ..models import NavInputs

        counts = np.array([len(m.nodes) for m in self.maps])
        N = 1 + int(counts.max())
        B, V = pano.mask.shape
        pos = np.zeros((B, N, 7), np.float32)
        local = np.zeros((B, V, 14), np.float32)
        for b, (m, o) in enumerate(zip(self.maps, obs)):
            # map nodes, the start, the candidates relative to the agent in one call (row by row, so each row is
            # what agent.map's separate calls give)
            n, cands = int(counts[b]), pano.cand_nodes[b]
            rel = relative_positions(
                m.graph, o.index, np.concatenate([self.node_array[b, :n], [m.start], cands]), o.heading
            )
            pos[b, 1 : n + 1] = rel[:n]
            local[b, : pano.n_views[b] + len(pano.obj_ids[b]), :7] = rel[n]
            local[b, : len(cands), 7:] = rel[n + 1 :]
        cand_idx = np.zeros(tuple(pano.mask.shape), np.int64)
        for b, cands in enumerate(pano.cand_nodes):
            if cands:
                cand_idx[b, : len(cands)] = [self.rows[b][c] for c in cands]
        device = self.device

        def tensor(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        inputs = NavInputs(
            txt_embeds=txt_embeds,
            txt_mask=txt_mask,
            view_embeds=view_embeds,
            view_mask=pano.mask,
            nav_types=pano.nav_types,
            local_pos=tensor(local),
            cand_gmap_idx=tensor(cand_idx),
            gmap_embeds=self.embeds[:, :N].clone(),
            gmap_mask=tensor(np.arange(N)[None, :] <= counts[:, None]),
            gmap_visited=tensor(self.visited[:, :N].copy()),
            gmap_step_ids=tensor(self.step_ids[:, :N].copy()),
            gmap_pos=tensor(pos),
            gmap_dists=tensor(self.dists[:, :N, :N].copy()),
        )
        return inputs, [list(m.nodes) for m in self.maps]


def _mode(engine: Engine):
    return torch.inference_mode() if engine.backend in ("torch", "torchscript") else torch.no_grad()


def greedy_rollout(
    engine: Engine,
    env: NavEnv,
    episodes: list,
    tokenizer,
    mode: str = "argmax",
    logits_hook=None,
    times: PhaseTimes | None = None,
) -> RolloutResult:
    """One batch of episodes to the end, greedily, as ``agent.rollout.rollout(mode="argmax")`` (same actions, the
    same end walk of an agent that never stops, the same objects grounded); ``RolloutResult.steps`` stays empty.
    ``times``: add this rollout's phases to it."""
    if mode != "argmax":
        raise ConfigError(f"the inference engine runs greedy episodes only (mode {mode!r})")
    with _mode(engine):
        return _episodes(engine, env, episodes, tokenizer, logits_hook, times)


def _episodes(engine: Engine, env: NavEnv, episodes: list, tokenizer, logits_hook, times) -> RolloutResult:
    tick = _Ticks(times)
    net, device = engine.net, engine.device
    obs = env.reset(episodes)
    tick("env")
    txt_ids, txt_mask = encode_instructions(episodes, tokenizer, device)
    txt_embeds = net.encode_text(txt_ids, txt_mask)
    tick("text")
    maps = MapInputs(env.agents, engine.config.hidden_size, device)
    stores = [a.features for a in env.agents]
    grounding = _Grounding(len(episodes), device) if env.objects is not None else None
    result = RolloutResult(trajectories=[])
    steps = 0
    while not env.all_done:
        active = [not a.done for a in env.agents]
        pano = engine.panorama(obs, stores)
        tick("inputs")
        view_embeds = net.encode_panorama(pano.feats, pano.loc, pano.nav_types, pano.mask)
        tick("panorama")
        for b, o in enumerate(obs):
            if active[b]:
                nv, nc = pano.n_views[b], len(pano.cand_nodes[b])
                maps.update(b, o, view_embeds[b, :nv].mean(0), pano.cand_nodes[b], view_embeds[b, :nc])
        inputs, nodes = maps.nav_inputs(txt_embeds, txt_mask, view_embeds, pano, obs)
        tick("inputs")
        out = net.navigate(inputs)
        tick("navigate")
        if logits_hook is not None:
            logits_hook(out, StepContext(steps, nodes, pano.cand_nodes, active))
        probs = torch.softmax(out.fused_logits.float(), dim=-1)
        choice = probs.argmax(-1).tolist()
        _check_finite(probs, active, env)
        stop = probs[:, 0].tolist()
        targets: list[int | None] = [None] * len(episodes)
        for b, a in enumerate(env.agents):
            if not active[b]:
                continue
            if grounding is not None:
                grounding.observe(b, a, pano, out, obs[b])
            maps.maps[b].stop_probs[a.node] = stop[b]
            targets[b] = None if choice[b] == 0 else nodes[b][choice[b] - 1]
        steps += 1
        if times is not None:
            times.decisions += sum(active)
        tick("inputs")
        obs = env.step(targets)
        tick("env")
    _finish(result, env, maps.maps, "argmax", grounding)
    tick("env")
    if times is not None:
        times.steps += steps
        times.episodes += len(episodes)
    return result
