"""The navigator: QAD (Navigable Query Generator + Instruction-Query Aligner), and its dense and
shared-bank baselines, selected by ``config.interaction``.

One decision step, top to bottom (``navigate``):
1. branch tokens: local = [STOP] + panorama tokens (+ 14-d position), global = [STOP] + map nodes
   (+ step id + 7-d position);
2. interaction:
   - ``qad``: learnable slots Q^L_0 [K_L,d], Q^G_0 [K_G,d] cross-attend to their branch (NQG, eq. 1-2,
     global keys biased by graph distance from the current node), the aligner runs self-attention over
     [Q^L; Q^G] and cross-attention to the instruction (IQA, eq. 3-5) -> state F* [B,K_L+K_G,d]; each
     branch token then cross-attends to F* once;
   - ``shared``: one bank of K_L+K_G slots attends to [local; global] tokens, then the same aligner/head;
   - ``dense`` (DUET): per branch, cross-modal layers (text cross-attention, self-attention with a
     graph-distance bias for the global branch, FFN) on the tokens themselves;
3. heads: a logit per token, DUET's dynamic gate and fusion onto the map nodes.
Batched tensors in and out; nothing is kept between calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .config import NavigatorConfig
from .encoders import PanoramaEncoder, TextEncoder
from .io import load_pretrained, save_pretrained
from .layers import MASK_VALUE, Block, ClsHead, key_bias

LOCAL_POS_DIM = 14  # start node relative to current (7) + candidate node relative to current (7)
GLOBAL_POS_DIM = 7  # [sin h, cos h, sin e, cos e, euclid/30, graphdist/30, hops/10]


@dataclass
class NavInputs:
    """One decision step. B batch, L words, V panorama tokens, N map nodes (row 0 = [STOP]).

    txt_embeds [B,L,d], txt_mask [B,L] bool; view_embeds [B,V,d], view_mask [B,V] bool,
    nav_types [B,V] long (0 view, 1 candidate, 2 object), local_pos [B,V,14], cand_gmap_idx [B,V] long
    (map index of each candidate token, 0 otherwise); gmap_embeds [B,N,d] (row 0 ignored),
    gmap_mask [B,N] bool, gmap_visited [B,N] bool, gmap_step_ids [B,N] long (t+1 for the node occupied at
    step t, 0 unvisited/[STOP]: the current node has the largest id), gmap_pos [B,N,7],
    gmap_dists [B,N,N] (graph distance in metres; 0 for [STOP]/padding, non-finite entries read as 0).
    """

    txt_embeds: torch.Tensor
    txt_mask: torch.Tensor
    view_embeds: torch.Tensor
    view_mask: torch.Tensor
    nav_types: torch.Tensor
    local_pos: torch.Tensor
    cand_gmap_idx: torch.Tensor
    gmap_embeds: torch.Tensor
    gmap_mask: torch.Tensor
    gmap_visited: torch.Tensor
    gmap_step_ids: torch.Tensor
    gmap_pos: torch.Tensor
    gmap_dists: torch.Tensor


@dataclass
class NavOutputs:
    """Scores of one step; invalid entries hold ``MASK_VALUE`` (softmax gives them exactly 0).

    global_logits, fused_logits, fused_mask [B,N] (valid: [STOP] and unvisited map nodes);
    local_logits, local_mask [B,1+V] (valid: [STOP] and candidate tokens); obj_logits, obj_mask [B,V];
    q_local [B,K_L,d], q_global [B,K_G,d] (queries before the aligner; None for dense or use_nqg=False);
    state [B,K,d] (F*, None for dense); attentions: name -> [per layer [B,H,Lq,Lk]] when requested.
    """

    global_logits: torch.Tensor
    local_logits: torch.Tensor
    fused_logits: torch.Tensor
    fused_mask: torch.Tensor
    local_mask: torch.Tensor
    obj_logits: torch.Tensor
    obj_mask: torch.Tensor
    q_local: torch.Tensor | None
    q_global: torch.Tensor | None
    state: torch.Tensor | None
    attentions: dict | None = None


def _finite(dists: torch.Tensor) -> torch.Tensor:
    return torch.where(torch.isfinite(dists), dists, torch.zeros_like(dists))


def _current_distances(gmap_dists, gmap_step_ids) -> torch.Tensor:
    """Graph distance ``[B,N]`` from the current node (largest step id) to every node."""
    dists = _finite(gmap_dists)
    current = gmap_step_ids.argmax(dim=1)
    return dists.gather(1, current[:, None, None].expand(-1, 1, dists.shape[-1])).squeeze(1)


class Navigator(nn.Module):
    """``encode_text``, ``encode_panorama`` and ``navigate`` for every interaction variant."""

    def __init__(self, config: NavigatorConfig):
        super().__init__()
        config.validate()
        self.config = config
        d, cfg = config.hidden_size, config

        def block(**kind):
            return Block(d, cfg.num_heads, cfg.dropout, ffn_mult=cfg.ffn_mult, **kind)

        norm = (lambda: nn.LayerNorm(d)) if cfg.query_norm else nn.Identity  # the distilled queries' last LN

        self.text = TextEncoder(cfg)
        self.pano = PanoramaEncoder(cfg)

        self.local_stop = nn.Parameter(torch.zeros(d))
        self.local_pos = nn.Sequential(nn.Linear(LOCAL_POS_DIM, d), nn.LayerNorm(d))
        self.local_norm = nn.LayerNorm(d)
        self.global_stop = nn.Parameter(torch.zeros(d))
        self.step_embed = nn.Embedding(cfg.max_steps, d)
        self.global_pos = nn.Sequential(nn.Linear(GLOBAL_POS_DIM, d), nn.LayerNorm(d))
        self.global_norm = nn.LayerNorm(d)

        if cfg.interaction == "dense":
            self.local_layers = nn.ModuleList(block(cross=True, self_attn=True) for _ in range(cfg.cross_layers))
            self.global_layers = nn.ModuleList(block(cross=True, self_attn=True) for _ in range(cfg.cross_layers))
            self.local_out_norm = nn.LayerNorm(d)
            self.global_out_norm = nn.LayerNorm(d)
            self.graph_bias = nn.Linear(1, 1)  # DUET's graph_sprels: a * dist + b on self-attention logits
        else:
            k_l, k_g = cfg.num_local_queries, cfg.num_global_queries
            if cfg.use_nqg and cfg.interaction == "qad":
                self.local_queries = nn.Parameter(torch.zeros(k_l, d))
                self.global_queries = nn.Parameter(torch.zeros(k_g, d))
                self.nqg_local = nn.ModuleList(
                    block(cross=True, attn_residual=cfg.nqg_attn_residual) for _ in range(cfg.nqg_layers)
                )
                self.nqg_global = nn.ModuleList(
                    block(cross=True, attn_residual=cfg.nqg_attn_residual) for _ in range(cfg.nqg_layers)
                )
                self.nqg_local_norm = norm()
                self.nqg_global_norm = norm()
                if cfg.slot_dist_bias:
                    self.slot_dist_scale = nn.Parameter(torch.zeros(k_g))  # per-slot a_k in a_k * dist(cur, j)
            elif cfg.use_nqg:
                self.queries = nn.Parameter(torch.zeros(k_l + k_g, d))
                self.nqg_shared = nn.ModuleList(
                    block(cross=True, attn_residual=cfg.nqg_attn_residual) for _ in range(cfg.nqg_layers)
                )
                self.nqg_shared_norm = norm()
                if cfg.slot_dist_bias:
                    self.slot_dist_scale = nn.Parameter(torch.zeros(k_l + k_g))
            if cfg.use_iqa:
                self.iqa_self = nn.ModuleList(
                    block(self_attn=True, attn_residual=cfg.iqa_self_residual) for _ in range(cfg.iqa_layers)
                )
                self.iqa_text = nn.ModuleList(block(cross=True) for _ in range(cfg.iqa_layers))
                self.iqa_norm = nn.LayerNorm(d) if cfg.state_norm else nn.Identity()
            self.head_local_attn = block(cross=True, ffn=False)
            self.head_global_attn = block(cross=True, ffn=False)
            if cfg.state_scoring:
                self.state_local = nn.Linear(d, d)
                self.state_global = nn.Linear(d, d)

        self.local_head = ClsHead(d)
        self.global_head = ClsHead(d)
        self.gate = ClsHead(d, 2 * d)
        self.obj_head = ClsHead(d)
        # goal-oriented data: object tokens also match the instruction's tokens directly
        self.obj_text = nn.Linear(d, d) if cfg.obj_feat_dim and cfg.obj_text_match else None
        self._init_weights()

    def _init_weights(self) -> None:
        """BERT-style init of everything but the (pretrained or self-initialised) text backbone."""
        for name, module in self.named_modules():
            if name.startswith("text.bert"):
                continue
            if isinstance(module, (nn.Linear, nn.Embedding)):
                nn.init.normal_(module.weight, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)
        for name, param in self.named_parameters():
            if name in ("local_stop", "global_stop", "local_queries", "global_queries", "queries"):
                nn.init.normal_(param, std=0.02)

    # ---- encoders -------------------------------------------------------------------------------
    def encode_text(self, txt_ids, txt_mask):
        """``[B,L] long, [B,L] bool -> [B,L,d]`` (once per episode)."""
        return self.text(txt_ids, txt_mask)

    def encode_panorama(self, view_feats, view_loc, nav_types, view_mask):
        """``[B,V,D], [B,V,7], [B,V] long, [B,V] bool -> [B,V,d]``."""
        return self.pano(view_feats, view_loc, nav_types, view_mask)

    # ---- one decision step ----------------------------------------------------------------------
    def navigate(self, x: NavInputs, return_attentions: bool = False) -> NavOutputs:
        attn: dict | None = {} if return_attentions else None
        local, local_mask = self._local_tokens(x)
        glob, global_mask = self._global_tokens(x)
        q_local = q_global = state = bonus = None
        if self.config.interaction == "dense":
            local, glob = self._dense(x, local, local_mask, glob, global_mask, attn)
        else:
            q_local, q_global = self._generate_queries(x, local, local_mask, glob, global_mask, attn)
            if q_local is not None:
                slots = torch.cat([q_local, q_global], dim=1)
                slot_mask = torch.ones(slots.shape[:2], dtype=torch.bool, device=slots.device)
            else:  # no NQG: the aligner works on the branch tokens themselves
                slots, slot_mask = torch.cat([local, glob], dim=1), torch.cat([local_mask, global_mask], dim=1)
            if self.config.use_iqa:
                state = self._align(slots, slot_mask, x, attn)
                memory, memory_mask = state, slot_mask
            else:  # no IQA: the queries are not grounded; the head reads them next to the instruction
                state = slots
                memory = torch.cat([slots, x.txt_embeds], dim=1)
                memory_mask = torch.cat([slot_mask, x.txt_mask], dim=1)
            memory_bias = key_bias(memory_mask)
            local, local_probs = self.head_local_attn(local, memory_bias, memory)
            glob, global_probs = self.head_global_attn(glob, memory_bias, memory)
            self._record(attn, "head_local", local_probs)
            self._record(attn, "head_global", global_probs)
            if self.config.state_scoring:
                bonus = self._state_scores(memory, memory_mask, local, glob)
        out = self._decide(x, local, local_mask, glob, global_mask, bonus)
        out.q_local, out.q_global, out.state, out.attentions = q_local, q_global, state, attn
        return out

    @staticmethod
    def _record(attn, name, probs):
        if attn is not None:
            attn.setdefault(name, []).append(probs)

    def _local_tokens(self, x: NavInputs):
        """[STOP] + panorama tokens ``[B,1+V,d]`` and mask; [STOP]'s position is the start-node part only."""
        batch = x.view_embeds.shape[0]
        start = x.local_pos[:, :1, :7]
        stop_pos = torch.cat([start, torch.zeros_like(start)], dim=-1)
        pos = torch.cat([stop_pos, x.local_pos], dim=1)
        tokens = torch.cat([self.local_stop.expand(batch, 1, -1), x.view_embeds], dim=1) + self.local_pos(pos)
        mask = torch.cat([x.view_mask.new_ones(batch, 1), x.view_mask], dim=1)
        return self.local_norm(tokens), mask

    def _global_tokens(self, x: NavInputs):
        """[STOP] + map nodes ``[B,N,d]`` with step and position embeddings, and mask ([STOP] valid)."""
        batch = x.gmap_embeds.shape[0]
        nodes = torch.cat([self.global_stop.expand(batch, 1, -1), x.gmap_embeds[:, 1:]], dim=1)
        tokens = nodes + self.step_embed(x.gmap_step_ids) + self.global_pos(x.gmap_pos)
        mask = torch.cat([x.gmap_mask.new_ones(batch, 1), x.gmap_mask[:, 1:]], dim=1)
        return self.global_norm(tokens), mask

    def _dense(self, x, local, local_mask, glob, global_mask, attn):
        txt_bias = key_bias(x.txt_mask)
        local_bias = key_bias(local_mask)
        dists = _finite(x.gmap_dists).unsqueeze(-1)  # [B,N,N,1]
        global_bias = key_bias(global_mask) + self.graph_bias(dists).squeeze(-1).unsqueeze(1)
        for layer in self.local_layers:
            local, probs = layer(local, txt_bias, x.txt_embeds, local_bias)
            self._record(attn, "local_text", probs)
        for layer in self.global_layers:
            glob, probs = layer(glob, txt_bias, x.txt_embeds, global_bias)
            self._record(attn, "global_text", probs)
        return self.local_out_norm(local), self.global_out_norm(glob)

    def _generate_queries(self, x, local, local_mask, glob, global_mask, attn):
        """NQG: ``q_local [B,K_L,d]``, ``q_global [B,K_G,d]``; (None, None) without it."""
        cfg = self.config
        if not cfg.use_nqg:
            return None, None
        batch = local.shape[0]
        cur_dist = _current_distances(x.gmap_dists, x.gmap_step_ids)[:, None, None, :]  # [B,1,1,N]
        if cfg.interaction == "qad":
            q_local = self.local_queries.expand(batch, -1, -1)
            local_bias = key_bias(local_mask)
            for layer in self.nqg_local:
                q_local, probs = layer(q_local, local_bias, local)
                self._record(attn, "nqg_local", probs)
            q_global = self.global_queries.expand(batch, -1, -1)
            global_bias = key_bias(global_mask)
            if cfg.slot_dist_bias:
                global_bias = global_bias + self.slot_dist_scale[None, None, :, None] * cur_dist
            for layer in self.nqg_global:
                q_global, probs = layer(q_global, global_bias, glob)
                self._record(attn, "nqg_global", probs)
            return self.nqg_local_norm(q_local), self.nqg_global_norm(q_global)
        tokens = torch.cat([local, glob], dim=1)
        no_dist = cur_dist.new_zeros(batch, 1, 1, local.shape[1])
        bias = key_bias(torch.cat([local_mask, global_mask], dim=1))
        if cfg.slot_dist_bias:
            bias = bias + self.slot_dist_scale[None, None, :, None] * torch.cat([no_dist, cur_dist], dim=-1)
        queries = self.queries.expand(batch, -1, -1)
        for layer in self.nqg_shared:
            queries, probs = layer(queries, bias, tokens)
            self._record(attn, "nqg_shared", probs)
        queries = self.nqg_shared_norm(queries)
        return queries[:, : cfg.num_local_queries], queries[:, cfg.num_local_queries :]

    def _align(self, slots, slot_mask, x, attn):
        """IQA: (self-attention + FFN, then instruction cross-attention + FFN) x N -> F* ``[B,K,d]``; the
        self-attention without its residual (eq. 3) where ``iqa_self_residual`` is off, a last LayerNorm
        where ``state_norm`` is on."""
        slot_bias, txt_bias = key_bias(slot_mask), key_bias(x.txt_mask)
        for self_layer, text_layer in zip(self.iqa_self, self.iqa_text):
            slots, _ = self_layer(slots, self_bias=slot_bias)
            slots, probs = text_layer(slots, txt_bias, x.txt_embeds)
            self._record(attn, "iqa_text", probs)
        return self.iqa_norm(slots)

    def _state_scores(self, memory, memory_mask, local, glob):
        """Bilinear scores of each local/global token against the state ``memory [B,K,d]``:
        ``([B,1+V], [B,N])``. They give every candidate a first-order, candidate-specific use of the
        instruction-grounded state (an additive cross-attention update does not, early in training).
        ``state_pooling`` "mean": against the mean of the K slots; "slots": the log-mean-exp of the K
        per-slot scores, which is at least the mean's score and lets one slot's match decide."""
        scale = memory.shape[-1] ** -0.5
        if self.config.state_pooling == "slots":
            count = memory_mask.sum(1).clamp(min=1).log()[:, None]  # [B,1]

            def score(tokens):  # [B,T,d] -> [B,T]
                sims = torch.einsum("btd,bkd->btk", tokens, memory).float() * scale
                return (sims.masked_fill(~memory_mask[:, None, :], MASK_VALUE).logsumexp(-1) - count).to(tokens.dtype)

            return score(self.state_local(local)), score(self.state_global(glob))
        weights = memory_mask.to(memory.dtype).unsqueeze(-1)
        pooled = (memory * weights).sum(1) / weights.sum(1).clamp(min=1)
        return (
            (self.state_local(local) * pooled[:, None]).sum(-1) * scale,
            (self.state_global(glob) * pooled[:, None]).sum(-1) * scale,
        )

    def _text_match(self, tokens, txt_embeds, txt_mask):
        """``[B,V]``: each token's best bilinear match with an instruction token (padding excluded), so
        an object can be picked by what the instruction names rather than through the pooled state."""
        assert self.obj_text is not None  # called only when built (cfg.obj_text_match)
        sims = torch.einsum("bvd,bld->bvl", self.obj_text(tokens), txt_embeds) * tokens.shape[-1] ** -0.5
        return sims.masked_fill(~txt_mask[:, None, :], MASK_VALUE).amax(-1)

    def _decide(self, x, local, local_mask, glob, global_mask, bonus=None) -> NavOutputs:
        """Heads (plus the state scores ``bonus``, on candidates and object tokens alike), DUET's dynamic
        gate and the fusion of local scores onto map nodes."""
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

        obj_mask = x.view_mask & (x.nav_types == 2)
        obj_scores = self.obj_head(local[:, 1:])
        if bonus is not None:  # the object tokens' own state scores: grounding reads the instruction too
            obj_scores = obj_scores + bonus[0][:, 1:]
        if self.obj_text is not None:
            obj_scores = obj_scores + self._text_match(local[:, 1:], x.txt_embeds, x.txt_mask)
        return NavOutputs(
            global_logits=global_scores.masked_fill(~fused_mask, MASK_VALUE),
            local_logits=local_scores.masked_fill(~local_valid, MASK_VALUE),
            fused_logits=fused.masked_fill(~fused_mask, MASK_VALUE),
            fused_mask=fused_mask,
            local_mask=local_valid,
            obj_logits=obj_scores.masked_fill(~obj_mask, MASK_VALUE),
            obj_mask=obj_mask,
            q_local=None,
            q_global=None,
            state=None,
        )

    # ---- persistence ----------------------------------------------------------------------------
    def save_pretrained(self, directory, share_text: bool = False) -> None:
        save_pretrained(self, directory, share_text=share_text)

    @classmethod
    def from_pretrained(cls, directory, map_location="cpu") -> "Navigator":
        return load_pretrained(cls, directory, map_location=map_location)
