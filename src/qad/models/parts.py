"""The parts of one decision step, in the order a step runs them (paper, "Method"; DUET for the substrate).

Shapes: B batch, L words, V panorama tokens, N map nodes (row 0 = [STOP]), K_L / K_G query slots, d width.

1. ``LocalBranchTokens`` / ``GlobalBranchTokens``: [STOP] + panorama tokens, [STOP] + map nodes, with their
   position (and step) embeddings.
2. An interaction (``INTERACTIONS``, chosen once by ``config.interaction``):
   - ``qad``: ``NavigableQueryGenerator`` (eq. 1-2) -> ``InstructionQueryAligner`` (eq. 3-5) -> ``QueryReadout``;
   - ``shared``: ``SharedQueryBank`` (one bank of K_L + K_G slots over both branches) -> the same aligner/readout;
   - ``dense``: ``DenseCrossModal``, DUET's cross-modal layers on the tokens themselves.
3. ``DualScaleFusion`` (DUET's dynamic gate and the fusion of local scores onto map nodes) and ``ObjectGrounding``.

Every switch of the config is a constructor argument of the part it changes; no part keeps state between calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from .config import NavigatorConfig
from .layers import MASK_VALUE, Block, ClsHead, key_bias

LOCAL_POS_DIM = 14  # start node relative to current (7) + candidate node relative to current (7)
GLOBAL_POS_DIM = 7  # [sin h, cos h, sin e, cos e, euclid/30, graphdist/30, hops/10]


def record(attn: dict | None, name: str, probs: torch.Tensor | None) -> None:
    """Append one layer's attention map ``[B,H,Lq,Lk]`` under ``name`` when maps are being collected."""
    if attn is not None and probs is not None:
        attn.setdefault(name, []).append(probs)


def finite(dists: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(dists), dists, torch.zeros_like(dists))


def current_distances(gmap_dists: torch.Tensor, gmap_step_ids: torch.Tensor) -> torch.Tensor:
    """Graph distance ``[B,N]`` from the current node (largest step id) to every node."""
    dists = finite(gmap_dists)
    current = gmap_step_ids.argmax(dim=1)
    return dists.gather(1, current[:, None, None].expand(-1, 1, dists.shape[-1])).squeeze(1)


# ---- 1. branch tokens ---------------------------------------------------------------------------------------
class LocalBranchTokens(nn.Module):
    """``[STOP] + panorama tokens [B,1+V,d]`` and their mask; [STOP]'s position is the start-node part only."""

    def __init__(self, d: int):
        super().__init__()
        self.stop = nn.Parameter(torch.zeros(d))
        self.pos = nn.Sequential(nn.Linear(LOCAL_POS_DIM, d), nn.LayerNorm(d))
        self.norm = nn.LayerNorm(d)

    def forward(self, view_embeds, view_mask, local_pos):
        """``view_embeds [B,V,d], view_mask [B,V], local_pos [B,V,14] -> ([B,1+V,d], [B,1+V] bool)``."""
        batch = view_embeds.shape[0]
        start = local_pos[:, :1, :7]
        stop_pos = torch.cat([start, torch.zeros_like(start)], dim=-1)
        pos = torch.cat([stop_pos, local_pos], dim=1)
        tokens = torch.cat([self.stop.expand(batch, 1, -1), view_embeds], dim=1) + self.pos(pos)
        mask = torch.cat([view_mask.new_ones(batch, 1), view_mask], dim=1)
        return self.norm(tokens), mask


class GlobalBranchTokens(nn.Module):
    """``[STOP] + map nodes [B,N,d]`` with step and position embeddings, and the mask ([STOP] valid)."""

    def __init__(self, d: int, max_steps: int):
        super().__init__()
        self.stop = nn.Parameter(torch.zeros(d))
        self.step_embed = nn.Embedding(max_steps, d)
        self.pos = nn.Sequential(nn.Linear(GLOBAL_POS_DIM, d), nn.LayerNorm(d))
        self.norm = nn.LayerNorm(d)

    def forward(self, gmap_embeds, gmap_mask, gmap_step_ids, gmap_pos):
        """``[B,N,d], [B,N] bool, [B,N] long, [B,N,7] -> ([B,N,d], [B,N] bool)`` (row 0 of the map is [STOP])."""
        batch = gmap_embeds.shape[0]
        nodes = torch.cat([self.stop.expand(batch, 1, -1), gmap_embeds[:, 1:]], dim=1)
        tokens = nodes + self.step_embed(gmap_step_ids) + self.pos(gmap_pos)
        mask = torch.cat([gmap_mask.new_ones(batch, 1), gmap_mask[:, 1:]], dim=1)
        return self.norm(tokens), mask


# ---- 2. the interaction -------------------------------------------------------------------------------------
@dataclass
class Interaction:
    """What an interaction hands the heads: the branch tokens after it (``local [B,1+V,d]``, ``glob [B,N,d]``),
    the state scores ``bonus`` (``([B,1+V], [B,N])`` or None), the NQG's queries ``q_local [B,K_L,d]``,
    ``q_global [B,K_G,d]`` and the state F* ``[B,K,d]`` (None where the variant has none)."""

    local: torch.Tensor
    glob: torch.Tensor
    bonus: tuple[torch.Tensor, torch.Tensor] | None = None
    q_local: torch.Tensor | None = None
    q_global: torch.Tensor | None = None
    state: torch.Tensor | None = None


class QueryGenerator(nn.Module):
    """What emits the slots the aligner works on: ``forward(x, local, local_mask, glob, global_mask, attn)`` ->
    ``(q_local [B,K_L,d] | None, q_global [B,K_G,d] | None, slots [B,K,d], slot_mask [B,K])``."""

    def slots(self) -> tuple[nn.Parameter, ...]:
        """The learnable query slots (initialised apart from the rest)."""
        return ()


class InteractionModule(nn.Module):
    """An interaction: ``forward(x, local, local_mask, glob, global_mask, attn) -> Interaction``."""

    def slots(self) -> tuple[nn.Parameter, ...]:
        return ()


def _blocks(cfg: NavigatorConfig, n: int, **kind) -> nn.ModuleList:
    return nn.ModuleList(
        Block(cfg.hidden_size, cfg.num_heads, cfg.dropout, ffn_mult=cfg.ffn_mult, **kind) for _ in range(n)
    )


def _final_norm(d: int, on: bool) -> nn.Module:
    return nn.LayerNorm(d) if on else nn.Identity()


class NavigableQueryGenerator(QueryGenerator):
    """NQG (eq. 1-2): K_L local and K_G global learnable slots; each set cross-attends to its own branch's tokens
    (then FFN with residual) for ``layers`` blocks, recomputed every step.

    ``attn_residual``: Q + CoAttn(Q, v, v) (False: eq. 1 as written, the attention's output replaces Q);
    ``query_norm``: a final LayerNorm on the emitted queries; ``slot_dist_bias``: a learned per-slot a_k adding
    a_k * dist(current, j) to the global slots' attention logits over map node j."""

    def __init__(
        self,
        cfg: NavigatorConfig,
        layers: int,
        k_local: int,
        k_global: int,
        attn_residual: bool,
        query_norm: bool,
        slot_dist_bias: bool,
    ):
        super().__init__()
        d = cfg.hidden_size
        self.local_queries = nn.Parameter(torch.zeros(k_local, d))
        self.global_queries = nn.Parameter(torch.zeros(k_global, d))
        self.local_layers = _blocks(cfg, layers, cross=True, attn_residual=attn_residual)
        self.global_layers = _blocks(cfg, layers, cross=True, attn_residual=attn_residual)
        self.local_norm = _final_norm(d, query_norm)
        self.global_norm = _final_norm(d, query_norm)
        self.slot_dist_scale = nn.Parameter(torch.zeros(k_global)) if slot_dist_bias else None

    def slots(self) -> tuple[nn.Parameter, ...]:
        return self.local_queries, self.global_queries

    def forward(self, x, local, local_mask, glob, global_mask, attn=None):
        """Branch tokens ``local [B,1+V,d]``, ``glob [B,N,d]`` (and masks) -> ``q_local [B,K_L,d]``,
        ``q_global [B,K_G,d]``, the slots ``[B,K_L+K_G,d]`` and their all-True mask ``[B,K_L+K_G]``."""
        batch = local.shape[0]
        # the slots enter as [1,K,d] and broadcast against the tokens: the first block's norm and query projection
        # of the learned slots are then constants (folded by graph runtimes), the values unchanged
        q_local = self.local_queries[None]
        local_bias = key_bias(local_mask)
        for layer in self.local_layers:
            q_local, probs = layer(q_local, local_bias, local)
            record(attn, "nqg_local", probs)
        q_global = self.global_queries[None]
        global_bias = key_bias(global_mask)
        if self.slot_dist_scale is not None:
            cur_dist = current_distances(x.gmap_dists, x.gmap_step_ids)[:, None, None, :]  # [B,1,1,N]
            global_bias = global_bias + self.slot_dist_scale[None, None, :, None] * cur_dist
        for layer in self.global_layers:
            q_global, probs = layer(q_global, global_bias, glob)
            record(attn, "nqg_global", probs)
        q_local = self.local_norm(q_local).expand(batch, -1, -1)  # a view where the blocks already broadcast
        q_global = self.global_norm(q_global).expand(batch, -1, -1)
        slots = torch.cat([q_local, q_global], dim=1)
        return q_local, q_global, slots, torch.ones(slots.shape[:2], dtype=torch.bool, device=slots.device)


class SharedQueryBank(QueryGenerator):
    """The shared-bank baseline: one bank of K_L + K_G slots attends to [local; global] tokens together; the
    first K_L outputs stand for the local queries, the rest for the global ones. Switches as the NQG's."""

    def __init__(
        self,
        cfg: NavigatorConfig,
        layers: int,
        k_local: int,
        k_global: int,
        attn_residual: bool,
        query_norm: bool,
        slot_dist_bias: bool,
    ):
        super().__init__()
        self.k_local = k_local
        self.queries = nn.Parameter(torch.zeros(k_local + k_global, cfg.hidden_size))
        self.layers = _blocks(cfg, layers, cross=True, attn_residual=attn_residual)
        self.norm = _final_norm(cfg.hidden_size, query_norm)
        self.slot_dist_scale = nn.Parameter(torch.zeros(k_local + k_global)) if slot_dist_bias else None

    def slots(self) -> tuple[nn.Parameter, ...]:
        return (self.queries,)

    def forward(self, x, local, local_mask, glob, global_mask, attn=None):
        """As ``NavigableQueryGenerator.forward``."""
        batch = local.shape[0]
        tokens = torch.cat([local, glob], dim=1)
        bias = key_bias(torch.cat([local_mask, global_mask], dim=1))
        if self.slot_dist_scale is not None:
            cur_dist = current_distances(x.gmap_dists, x.gmap_step_ids)[:, None, None, :]
            no_dist = cur_dist.new_zeros(batch, 1, 1, local.shape[1])
            bias = bias + self.slot_dist_scale[None, None, :, None] * torch.cat([no_dist, cur_dist], dim=-1)
        queries = self.queries.expand(batch, -1, -1)
        for layer in self.layers:
            queries, probs = layer(queries, bias, tokens)
            record(attn, "nqg_shared", probs)
        queries = self.norm(queries)
        mask = torch.ones(queries.shape[:2], dtype=torch.bool, device=queries.device)
        return queries[:, : self.k_local], queries[:, self.k_local :], queries, mask


class BranchTokensAsSlots(QueryGenerator):
    """No NQG (ablation): the aligner works on the branch tokens themselves; no queries are emitted."""

    def forward(self, x, local, local_mask, glob, global_mask, attn=None):
        return None, None, torch.cat([local, glob], dim=1), torch.cat([local_mask, global_mask], dim=1)


class InstructionQueryAligner(nn.Module):
    """IQA (eq. 3-5): (self-attention over the concatenated slots + FFN, then cross-attention to the instruction
    + FFN) x ``layers`` -> the state F*. ``self_residual`` False: eq. 3 as written (Q^ = MHSA(Q)); ``state_norm``:
    a final LayerNorm on F*."""

    def __init__(self, cfg: NavigatorConfig, layers: int, self_residual: bool, state_norm: bool):
        super().__init__()
        self.self_layers = _blocks(cfg, layers, self_attn=True, attn_residual=self_residual)
        self.text_layers = _blocks(cfg, layers, cross=True)
        self.norm = _final_norm(cfg.hidden_size, state_norm)

    def forward(self, slots, slot_mask, txt_embeds, txt_mask, attn=None):
        """``slots [B,K,d], slot_mask [B,K], txt_embeds [B,L,d], txt_mask [B,L]`` -> (F* ``[B,K,d]``, the memory
        the heads read ``[B,K,d]`` and its mask ``[B,K]``: F* itself)."""
        slot_bias, txt_bias = key_bias(slot_mask), key_bias(txt_mask)
        for self_layer, text_layer in zip(self.self_layers, self.text_layers):
            slots, _ = self_layer(slots, self_bias=slot_bias)
            slots, probs = text_layer(slots, txt_bias, txt_embeds)
            record(attn, "iqa_text", probs)
        state = self.norm(slots)
        return state, state, slot_mask


class UngroundedMemory(nn.Module):
    """No IQA (ablation): the queries are not grounded; the heads read [slots; instruction]."""

    def forward(self, slots, slot_mask, txt_embeds, txt_mask, attn=None):
        return slots, torch.cat([slots, txt_embeds], dim=1), torch.cat([slot_mask, txt_mask], dim=1)


class MeanStateScorer(nn.Module):
    """Bilinear scores of each local/global token against the mean of the K state slots: ``([B,1+V], [B,N])``.
    They give every candidate a first-order, candidate-specific use of the instruction-grounded state (an
    additive cross-attention update does not, early in training)."""

    def __init__(self, d: int):
        super().__init__()
        self.local = nn.Linear(d, d)
        self.glob = nn.Linear(d, d)

    def forward(self, memory, memory_mask, local, glob):
        """``memory [B,K,d], memory_mask [B,K], local [B,1+V,d], glob [B,N,d] -> ([B,1+V], [B,N])``."""
        scale = memory.shape[-1] ** -0.5
        weights = memory_mask.to(memory.dtype).unsqueeze(-1)
        pooled = (memory * weights).sum(1) / weights.sum(1).clamp(min=1)
        return (
            (self.local(local) * pooled[:, None]).sum(-1) * scale,
            (self.glob(glob) * pooled[:, None]).sum(-1) * scale,
        )


class SlotStateScorer(MeanStateScorer):
    """As ``MeanStateScorer``, but the log-mean-exp of the K per-slot scores: at least the mean's score, and one
    slot's match can decide."""

    def forward(self, memory, memory_mask, local, glob):
        scale = memory.shape[-1] ** -0.5
        count = memory_mask.sum(1).clamp(min=1).log()[:, None]  # [B,1]

        def score(tokens):  # [B,T,d] -> [B,T]
            sims = torch.einsum("btd,bkd->btk", tokens, memory).float() * scale
            return (sims.masked_fill(~memory_mask[:, None, :], MASK_VALUE).logsumexp(-1) - count).to(tokens.dtype)

        return score(self.local(local)), score(self.glob(glob))


STATE_SCORERS = {"mean": MeanStateScorer, "slots": SlotStateScorer}


class QueryReadout(nn.Module):
    """Each branch token cross-attends once to the memory (F*, or [slots; instruction] without IQA); with a
    ``scorer`` (``state_scoring``), the bilinear state scores are added to the heads' scores."""

    def __init__(self, cfg: NavigatorConfig, scorer: nn.Module | None):
        super().__init__()
        d = cfg.hidden_size
        self.local_attn = Block(d, cfg.num_heads, cfg.dropout, cross=True, ffn=False, ffn_mult=cfg.ffn_mult)
        self.global_attn = Block(d, cfg.num_heads, cfg.dropout, cross=True, ffn=False, ffn_mult=cfg.ffn_mult)
        self.scorer = scorer

    def forward(self, local, glob, memory, memory_mask, attn=None):
        """-> ``local [B,1+V,d]``, ``glob [B,N,d]`` after the readout, and the state scores (or None)."""
        memory_bias = key_bias(memory_mask)
        local, local_probs = self.local_attn(local, memory_bias, memory)
        glob, global_probs = self.global_attn(glob, memory_bias, memory)
        record(attn, "head_local", local_probs)
        record(attn, "head_global", global_probs)
        bonus = None if self.scorer is None else self.scorer(memory, memory_mask, local, glob)
        return local, glob, bonus


class QueryInteraction(InteractionModule):
    """Queries -> aligner -> readout (the ``qad`` and ``shared`` interactions)."""

    def __init__(self, generator: QueryGenerator, aligner: nn.Module, readout: QueryReadout):
        super().__init__()
        self.generator = generator
        self.aligner = aligner
        self.readout = readout

    def slots(self) -> tuple[nn.Parameter, ...]:
        return self.generator.slots()

    def forward(self, x, local, local_mask, glob, global_mask, attn=None) -> Interaction:
        q_local, q_global, slots, slot_mask = self.generator(x, local, local_mask, glob, global_mask, attn)
        state, memory, memory_mask = self.aligner(slots, slot_mask, x.txt_embeds, x.txt_mask, attn)
        local, glob, bonus = self.readout(local, glob, memory, memory_mask, attn)
        return Interaction(local, glob, bonus, q_local, q_global, state)


class DenseCrossModal(InteractionModule):
    """The dense baseline (DUET): per branch, ``layers`` cross-modal blocks (instruction cross-attention,
    self-attention, FFN) on the tokens themselves; the global self-attention biased by a * dist + b (DUET's
    graph_sprels) over graph distances."""

    def __init__(self, cfg: NavigatorConfig, layers: int):
        super().__init__()
        d = cfg.hidden_size
        self.local_layers = _blocks(cfg, layers, cross=True, self_attn=True)
        self.global_layers = _blocks(cfg, layers, cross=True, self_attn=True)
        self.local_out_norm = nn.LayerNorm(d)
        self.global_out_norm = nn.LayerNorm(d)
        self.graph_bias = nn.Linear(1, 1)

    def forward(self, x, local, local_mask, glob, global_mask, attn=None) -> Interaction:
        txt_bias = key_bias(x.txt_mask)
        local_bias = key_bias(local_mask)
        dists = finite(x.gmap_dists).unsqueeze(-1)  # [B,N,N,1]
        global_bias = key_bias(global_mask) + self.graph_bias(dists).squeeze(-1).unsqueeze(1)
        for layer in self.local_layers:
            local, probs = layer(local, txt_bias, x.txt_embeds, local_bias)
            record(attn, "local_text", probs)
        for layer in self.global_layers:
            glob, probs = layer(glob, txt_bias, x.txt_embeds, global_bias)
            record(attn, "global_text", probs)
        return Interaction(self.local_out_norm(local), self.global_out_norm(glob))


def _query_interaction(cfg: NavigatorConfig, bank: type[NavigableQueryGenerator | SharedQueryBank]) -> QueryInteraction:
    generator: QueryGenerator = BranchTokensAsSlots()
    if cfg.use_nqg:
        generator = bank(
            cfg,
            cfg.nqg_layers,
            cfg.num_local_queries,
            cfg.num_global_queries,
            attn_residual=cfg.nqg_attn_residual,
            query_norm=cfg.query_norm,
            slot_dist_bias=cfg.slot_dist_bias,
        )
    aligner: nn.Module = UngroundedMemory()
    if cfg.use_iqa:
        aligner = InstructionQueryAligner(
            cfg, cfg.iqa_layers, self_residual=cfg.iqa_self_residual, state_norm=cfg.state_norm
        )
    scorer = STATE_SCORERS[cfg.state_pooling](cfg.hidden_size) if cfg.state_scoring else None
    return QueryInteraction(generator, aligner, QueryReadout(cfg, scorer))


# config.interaction -> the builder of its interaction module
INTERACTIONS: dict[str, Callable[[NavigatorConfig], InteractionModule]] = {
    "qad": lambda cfg: _query_interaction(cfg, NavigableQueryGenerator),
    "shared": lambda cfg: _query_interaction(cfg, SharedQueryBank),
    "dense": lambda cfg: DenseCrossModal(cfg, cfg.cross_layers),
}


# ---- 3. heads -----------------------------------------------------------------------------------------------
class DualScaleFusion(nn.Module):
    """DUET's dynamic fusion: sigma = sigmoid(gate([g_STOP; l_STOP])); global scores x sigma, local scores
    x (1 - sigma), each local candidate's score added onto its map node (a visited candidate's onto every
    unvisited node: backtracking), [STOP] the sum of both branches' [STOP] scores."""

    def __init__(self, d: int):
        super().__init__()
        self.local_head = ClsHead(d)
        self.global_head = ClsHead(d)
        self.gate = ClsHead(d, 2 * d)

    def forward(self, x, local, local_mask, glob, global_mask, bonus=None):
        """-> ``global [B,N]``, ``local [B,1+V]``, ``fused [B,N]`` scores (unmasked), the fused mask ``[B,N]``
        (valid: [STOP] and unvisited map nodes) and the local mask ``[B,1+V]`` ([STOP] and candidates)."""
        sigma = torch.sigmoid(self.gate(torch.cat([glob[:, 0], local[:, 0]], dim=-1)))[:, None]  # [B,1]
        local_scores, global_scores = self.local_head(local), self.global_head(glob)
        if bonus is not None:
            local_scores, global_scores = local_scores + bonus[0], global_scores + bonus[1]
        global_scores = global_scores * sigma  # [B,N]
        local_scores = local_scores * (1 - sigma)  # [B,1+V]

        cand = x.view_mask & (x.nav_types == 1)  # [B,V]
        local_valid = torch.cat([cand.new_ones(cand.shape[0], 1), cand], dim=1)
        fused_mask = global_mask & ~x.gmap_visited
        fused_mask = torch.cat([fused_mask.new_ones(fused_mask.shape[0], 1), fused_mask[:, 1:]], dim=1)

        cand_scores = local_scores[:, 1:]
        idx = torch.where(cand, x.cand_gmap_idx, torch.zeros_like(x.cand_gmap_idx))
        cand_visited = x.gmap_visited.gather(1, idx) & cand
        fresh = cand & ~cand_visited
        backtrack = (cand_scores * cand_visited).sum(dim=1, keepdim=True)  # [B,1]
        from_cand = torch.zeros_like(global_scores).scatter_add(1, idx, cand_scores * fresh)
        is_cand_node = torch.zeros_like(global_scores).scatter_add(1, idx, fresh.to(global_scores.dtype)) > 0
        fused = global_scores + torch.where(is_cand_node, from_cand, backtrack)
        fused = torch.cat([global_scores[:, :1] + local_scores[:, :1], fused[:, 1:]], dim=1)
        return global_scores, local_scores, fused, fused_mask, local_valid


class ObjectGrounding(nn.Module):
    """Object tokens' scores ``[B,V]``: a head on the tokens, plus their state scores, plus (``text_match``) each
    token's best bilinear match with an instruction token, so an object can be picked by what the instruction
    names rather than through the pooled state."""

    def __init__(self, d: int, text_match: bool):
        super().__init__()
        self.head = ClsHead(d)
        self.text_match = nn.Linear(d, d) if text_match else None

    def forward(self, x, local, bonus=None):
        """``local [B,1+V,d]`` (after the interaction) -> object scores ``[B,V]`` (unmasked) and their mask."""
        tokens = local[:, 1:]
        scores = self.head(tokens)
        if bonus is not None:
            scores = scores + bonus[0][:, 1:]
        if self.text_match is not None:
            sims = torch.einsum("bvd,bld->bvl", self.text_match(tokens), x.txt_embeds) * tokens.shape[-1] ** -0.5
            scores = scores + sims.masked_fill(~x.txt_mask[:, None, :], MASK_VALUE).amax(-1)
        return scores, x.view_mask & (x.nav_types == 2)
