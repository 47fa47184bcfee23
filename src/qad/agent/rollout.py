"""One rollout loop for training and inference: the environment steps, the maps grow, the model scores.

Modes: ``teacher`` (follow the expert, supervise with it: teacher forcing), ``sample`` (act with
sampled actions, supervise every visited state with the expert: DAgger), ``argmax`` (greedy
inference; an agent that never stops ends at the visited node of highest stop probability, and that
walk counts in its trajectory). ``followers`` (e.g. a frozen distillation teacher) are run on exactly
the states the driving model visits; their outputs are returned beside the driver's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import torch

from ..data.annotations import Episode
from ..data.geometry import soon_angles
from ..env.env import NavEnv, Observation
from ..env.expert import ExpertPolicy
from .map import TopoMap, global_batch, local_positions, pano_batch

if TYPE_CHECKING:
    from ..models.navigator import NavOutputs

IGNORE = -100


@dataclass
class StepContext:
    """What a ``logits_hook`` sees of one decision step: its index, per agent the graph nodes of map rows 1..
    (``nodes``; row 0 is STOP), the current viewpoint's navigable neighbours (``candidates``) and whether the agent
    still acts (``active``)."""

    step: int
    nodes: list[list[int]]
    candidates: list[list[int]]
    active: list[bool]


# ``hook(outputs, context)``: may change ``outputs.fused_logits`` in place (e.g. mask actions) before the step acts
LogitsHook = Callable[["NavOutputs", StepContext], None]


@dataclass
class StepRecord:
    """What one decision step produced: the driver's outputs, each follower's, the labels ``[B]`` and
    which agents were still acting ``active [B]``."""

    outputs: NavOutputs
    follower_outputs: list
    labels: torch.Tensor
    active: torch.Tensor
    nodes: list[list[int]]  # per agent, the graph node of map rows 1..
    current: list[int]  # per agent, the graph node it stood on
    obj_labels: torch.Tensor | None = None  # [B] token index of the target object at a goal, else IGNORE


@dataclass
class RolloutResult:
    trajectories: list[dict]
    steps: list[StepRecord] = field(default_factory=list)
    stop_nodes: list[str] = field(default_factory=list)
    goal_dists: list = field(default_factory=list)  # per agent: [N] metres from each node to its nearest goal, or None


def encode_instructions(episodes: list[Episode], tokenizer, device) -> tuple[torch.Tensor, torch.Tensor]:
    for ep in episodes:
        if ep.token_ids is None:
            ep.token_ids = tokenizer.encode(ep.instruction)
    ids, mask = tokenizer.pad([ep.token_ids for ep in episodes])
    return torch.from_numpy(ids).to(device), torch.from_numpy(mask).to(device)


def nav_inputs(txt_embeds, txt_mask, view_embeds, pano, maps: list[TopoMap], obs: list[Observation]):
    """The model's NavInputs for the agents at ``obs``, whose panorama tokens are ``pano`` (encoded as
    ``view_embeds [B,V,d]``) and whose maps are ``maps``; returns (NavInputs, GlobalBatch)."""
    from ..models import NavInputs

    cur = [o.index for o in obs]
    heads = [o.heading for o in obs]
    gb = global_batch(maps, cur, heads, view_embeds.shape[-1], device=view_embeds.device)
    cand_idx = torch.zeros(pano.mask.shape, dtype=torch.long, device=view_embeds.device)
    for b, cands in enumerate(pano.cand_nodes):
        row = {n: i + 1 for i, n in enumerate(gb.nodes[b])}
        if cands:
            cand_idx[b, : len(cands)] = torch.tensor([row[c] for c in cands])
    inputs = NavInputs(
        txt_embeds=txt_embeds,
        txt_mask=txt_mask,
        view_embeds=view_embeds,
        view_mask=pano.mask,
        nav_types=pano.nav_types,
        local_pos=local_positions(maps, cur, heads, pano),
        cand_gmap_idx=cand_idx,
        gmap_embeds=gb.embeds,
        gmap_mask=gb.mask,
        gmap_visited=gb.visited,
        gmap_step_ids=gb.step_ids,
        gmap_pos=gb.pos,
        gmap_dists=gb.dists,
    )
    return inputs, gb


class _Track:
    """A model and its own maps (node embeddings come from that model's panorama encoder)."""

    def __init__(self, model, env: NavEnv, txt_mask, txt_embeds):
        self.model = model
        self.maps = [TopoMap(a.graph, a.node) for a in env.agents]
        self.txt_embeds = txt_embeds
        self.txt_mask = txt_mask

    def step(self, obs: list[Observation], active: list[bool], attentions: bool = False):
        model = self.model
        pano = pano_batch(obs, device=self.txt_mask.device, feat_dim=model.config.feat_dim)
        view_embeds = model.encode_panorama(pano.feats, pano.loc, pano.nav_types, pano.mask)
        for b, o in enumerate(obs):
            if active[b]:
                nv, nc = pano.n_views[b], len(pano.cand_nodes[b])
                self.maps[b].update(
                    o.index, o.step, view_embeds[b, :nv].mean(0), pano.cand_nodes[b], view_embeds[b, :nc]
                )
        inputs, gb = nav_inputs(self.txt_embeds, self.txt_mask, view_embeds, pano, self.maps, obs)
        self.pano = pano
        return model.navigate(inputs, return_attentions=attentions), gb


def _check_finite(probs: torch.Tensor, active: list[bool], env: NavEnv) -> None:
    """DataError naming the first active episode whose action distribution is not finite (NaN/inf logits: features
    or weights the model cannot use, e.g. a feature of 1e38)."""
    finite = torch.isfinite(probs).all(-1)
    if bool(finite.all()):
        return
    bad = (~finite).tolist()
    for b, a in enumerate(env.agents):
        if active[b] and bad[b]:
            from ..errors import DataError

            raise DataError(
                f"episode {a.episode.instr_id}",
                f"the model's action scores at viewpoint {a.graph.viewpoints[a.node]} of scan {a.episode.scan} "
                "are not finite (NaN/inf): its input features or weights hold values it cannot use (e.g. a feature "
                "of 1e38); no prediction is written",
            )


def rollout(
    model,
    env: NavEnv,
    episodes: list[Episode],
    tokenizer,
    mode: str = "argmax",
    expert: ExpertPolicy | None = None,
    followers=(),
    generator: torch.Generator | None = None,
    txt_embeds: torch.Tensor | None = None,
    attentions: bool = False,
    temperature: float = 1.0,
    expert_prob: float = 0.0,
    logits_hook: LogitsHook | None = None,
) -> RolloutResult:
    """Run one batch of episodes to the end. Labels are expert actions as map-row indices (0 = STOP).

    ``temperature`` shapes the ``sample`` mode's action distribution (softmax of logits / T; 0 acts
    greedily, still supervised by the expert at every visited state). ``expert_prob`` (DAgger's beta) makes
    each agent of a ``sample`` rollout take the expert's action instead of its own at each step with that
    probability (drawn from ``generator``).

    ``txt_embeds`` ``[B,L,d]`` reuses the driver's instruction encoding (e.g. across the two rollouts
    of a DAgger iteration); by default it is computed here. ``attentions`` asks every model for its
    attention maps (MAGIC-style distillation). ``logits_hook`` sees the driver's outputs of every step before it
    acts (``LogitsHook``).
    """
    expert = _expert_for(mode, expert)
    device = next(model.parameters()).device
    obs = env.reset(episodes)
    txt_ids, txt_mask = encode_instructions(episodes, tokenizer, device)
    if txt_embeds is None:
        txt_embeds = model.encode_text(txt_ids, txt_mask)
    track = _Track(model, env, txt_mask, txt_embeds)
    with torch.no_grad():
        follower_tracks = [_Track(f, env, txt_mask, f.encode_text(txt_ids, txt_mask)) for f in followers]
    result = RolloutResult(trajectories=[])
    result.goal_dists = _goal_dists(env)
    grounding = _Grounding(len(episodes), device) if env.objects is not None else None
    while not env.all_done:
        active = [not a.done for a in env.agents]
        out, gb = track.step(obs, active, attentions)
        with torch.no_grad():
            f_outs = [ft.step(obs, active, attentions)[0] for ft in follower_tracks]
        if logits_hook is not None:
            logits_hook(out, StepContext(len(result.steps), gb.nodes, track.pano.cand_nodes, active))
        probs, choice, follow_expert = _act(out.fused_logits, mode, temperature, generator, expert_prob)
        if mode == "argmax":  # evaluation: a non-finite score is an error naming the episode, never a prediction
            _check_finite(probs, active, env)
        labels = torch.full((len(episodes),), IGNORE, dtype=torch.long, device=device)
        obj_labels = grounding.start_step() if grounding is not None else None
        targets: list[int | None] = [None] * len(episodes)
        for b, a in enumerate(env.agents):
            if not active[b]:
                continue
            if grounding is not None:
                grounding.observe(b, a, track.pano, out, obs[b])
            track.maps[b].stop_probs[a.node] = float(probs[b, 0])
            rows = gb.nodes[b]
            target = None
            if expert is not None:
                target, labels[b] = _expert_label(expert, a, track.maps[b], rows, out.fused_mask[b])
            if mode == "teacher" or follow_expert[b]:
                targets[b] = target
            else:
                targets[b] = None if choice[b] == 0 else rows[choice[b] - 1]
        result.steps.append(
            StepRecord(
                out,
                f_outs,
                labels,
                torch.tensor(active, device=device),
                gb.nodes,
                [a.node for a in env.agents],
                obj_labels,
            )
        )
        obs = env.step(targets)
    _finish(result, env, track.maps, mode, grounding)
    return result


def _expert_for(mode: str, expert: ExpertPolicy | None) -> ExpertPolicy | None:
    """The expert a rollout of ``mode`` labels with: the given one, or the mode's default (none for argmax)."""
    if mode not in ("teacher", "sample", "argmax"):
        raise ValueError(f"unknown rollout mode {mode!r}")
    if mode != "argmax" and expert is None:
        return ExpertPolicy("path" if mode == "teacher" else "spl")
    if mode == "teacher" and expert is not None and expert.kind != "path":
        raise ValueError("teacher forcing follows the reference path (expert 'path')")
    return expert


def _goal_dists(env: NavEnv) -> list:
    """Per agent: every node's distance to its nearest goal ``[N]`` (None without goals)."""
    return [
        a.graph.dist[:, [a.graph.index[g] for g in a.episode.goals]].min(1) if a.episode.goals else None
        for a in env.agents
    ]


def _act(logits: torch.Tensor, mode: str, temperature: float, generator, expert_prob: float):
    """The step's action probabilities ``[B,N]`` (softmax of the fused logits), each agent's own choice (a map row:
    sampled in ``sample`` mode at ``temperature`` > 0, else the argmax) and whether it follows the expert instead
    (DAgger's beta, ``sample`` mode only)."""
    probs = torch.softmax(logits.detach().float(), dim=-1)
    if mode == "sample" and temperature > 0:
        acting = probs if temperature == 1.0 else torch.softmax(logits.detach().float() / temperature, dim=-1)
        choice = torch.multinomial(acting, 1, generator=generator).squeeze(1).tolist()
    else:
        choice = probs.argmax(-1).tolist()
    batch = logits.shape[0]
    if mode == "sample" and expert_prob > 0:
        follow = (torch.rand(batch, generator=generator) < expert_prob).tolist()
    else:
        follow = [False] * batch
    return probs, choice, follow


def _expert_label(expert: ExpertPolicy, agent, topo: TopoMap, rows: list[int], fused_mask: torch.Tensor):
    """The expert's next node for ``agent`` (None: STOP) and its label, the map row to score (0 STOP), or IGNORE
    where the target is visited or unmapped (no frontier left)."""
    history = [agent.graph.index[t[0]] for t in agent.trajectory] if expert.kind == "ndtw" else None
    target = expert(agent.graph, agent.episode, agent.node, agent.step, topo.frontier(), history)
    row = 0 if target is None else rows.index(target) + 1 if target in rows else -1
    return target, row if row >= 0 and bool(fused_mask[row]) else IGNORE


class _Grounding:
    """Object grounding along a rollout: the best-scored object seen at each node (its id and absolute heading and
    elevation), and each step's object labels ``[B]`` (the target's token at a goal viewpoint, else IGNORE)."""

    def __init__(self, batch: int, device):
        self.batch, self.device = batch, device
        self.node_objects: list[dict[int, tuple[str, tuple[float, float]]]] = [{} for _ in range(batch)]
        self.labels = torch.full((batch,), IGNORE, dtype=torch.long, device=device)

    def start_step(self) -> torch.Tensor:
        self.labels = torch.full((self.batch,), IGNORE, dtype=torch.long, device=self.device)
        return self.labels

    def observe(self, b: int, agent, pano, out, obs: Observation) -> None:
        ids = pano.obj_ids[b]
        if not ids:
            return
        first = pano.n_views[b]
        k = int(out.obj_logits[b, first : first + len(ids)].argmax())
        assert obs.objects is not None  # ids come from them
        heading, elevation = (float(x) for x in obs.objects.directions[k])
        self.node_objects[b][agent.node] = (ids[k], (heading, elevation))
        ep = agent.episode
        if ep.obj_id is not None and agent.graph.viewpoints[agent.node] in ep.goals and ep.obj_id in ids:
            self.labels[b] = first + ids.index(ep.obj_id)

    def predict(self, trajectories: list[dict], agents) -> None:
        """Each trajectory's ``pred_objid`` (and SOON's direction) from the objects seen where it ended."""
        for b, (traj, a) in enumerate(zip(trajectories, agents)):
            objid, direction = self.node_objects[b].get(a.node, (None, None))
            traj["pred_objid"] = objid
            if a.episode.dataset == "soon" and direction is not None:  # SOON grounds by direction
                traj["obj_heading"], traj["obj_elevation"] = soon_angles(*direction)


def _finish(result: RolloutResult, env: NavEnv, maps: list[TopoMap], mode: str, grounding: _Grounding | None) -> None:
    """End the rollout: in ``argmax`` mode an agent that never stopped ends at its visited node of highest stop
    probability (that walk counts in its trajectory); the trajectories, and the objects they ground."""
    for b, a in enumerate(env.agents):
        if mode == "argmax" and not a.stopped:
            sp = maps[b].stop_probs
            best = max(sp, key=lambda node: sp[node]) if sp else a.node
            env.teleport_walk(b, best)
        result.stop_nodes.append(a.graph.viewpoints[a.node])
    result.trajectories = env.trajectories()
    if grounding is not None:
        grounding.predict(result.trajectories, env.agents)
