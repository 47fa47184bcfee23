"""The navigator: QAD (Navigable Query Generator + Instruction-Query Aligner), and its dense and
shared-bank baselines, selected once by ``config.interaction`` (``parts.INTERACTIONS``).

One decision step, top to bottom (``forward``; the parts are in ``parts.py``):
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
from .layers import MASK_VALUE
from .parts import (
    GLOBAL_POS_DIM,
    INTERACTIONS,
    LOCAL_POS_DIM,
    DualScaleFusion,
    GlobalBranchTokens,
    LocalBranchTokens,
    ObjectGrounding,
)

__all__ = ["GLOBAL_POS_DIM", "LOCAL_POS_DIM", "LEGACY_KEYS", "Navigator", "NavInputs", "NavOutputs"]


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


# Checkpoints written before the parts were modules (the shipped demo weights among them): the first component
# of each old tensor name -> its module path now; ``Navigator.upgrade_state_dict`` applies it.
LEGACY_KEYS = {
    "local_stop": "local_tokens.stop",
    "local_pos": "local_tokens.pos",
    "local_norm": "local_tokens.norm",
    "global_stop": "global_tokens.stop",
    "step_embed": "global_tokens.step_embed",
    "global_pos": "global_tokens.pos",
    "global_norm": "global_tokens.norm",
    # qad
    "local_queries": "interaction.generator.local_queries",
    "global_queries": "interaction.generator.global_queries",
    "nqg_local": "interaction.generator.local_layers",
    "nqg_global": "interaction.generator.global_layers",
    "nqg_local_norm": "interaction.generator.local_norm",
    "nqg_global_norm": "interaction.generator.global_norm",
    "slot_dist_scale": "interaction.generator.slot_dist_scale",
    # shared
    "queries": "interaction.generator.queries",
    "nqg_shared": "interaction.generator.layers",
    "nqg_shared_norm": "interaction.generator.norm",
    "iqa_self": "interaction.aligner.self_layers",
    "iqa_text": "interaction.aligner.text_layers",
    "iqa_norm": "interaction.aligner.norm",
    "head_local_attn": "interaction.readout.local_attn",
    "head_global_attn": "interaction.readout.global_attn",
    "state_local": "interaction.readout.scorer.local",
    "state_global": "interaction.readout.scorer.glob",
    # dense
    "local_layers": "interaction.local_layers",
    "global_layers": "interaction.global_layers",
    "local_out_norm": "interaction.local_out_norm",
    "global_out_norm": "interaction.global_out_norm",
    "graph_bias": "interaction.graph_bias",
    # heads
    "local_head": "fusion.local_head",
    "global_head": "fusion.global_head",
    "gate": "fusion.gate",
    "obj_head": "grounding.head",
    "obj_text": "grounding.text_match",
}


class Navigator(nn.Module):
    """``encode_text`` and ``encode_panorama`` (once per episode / step), then ``forward`` (= ``navigate``): one
    decision step for every interaction variant."""

    def __init__(self, config: NavigatorConfig):
        super().__init__()
        config.validate()
        self.config = config
        d = config.hidden_size
        self.text = TextEncoder(config)
        self.pano = PanoramaEncoder(config)
        self.local_tokens = LocalBranchTokens(d)
        self.global_tokens = GlobalBranchTokens(d, config.max_steps)
        self.interaction = INTERACTIONS[config.interaction](config)
        self.fusion = DualScaleFusion(d)
        self.grounding = ObjectGrounding(d, text_match=bool(config.obj_feat_dim and config.obj_text_match))
        self._init_weights()

    def _init_weights(self) -> None:
        """BERT-style init of everything but the (pretrained or self-initialised) text backbone; the [STOP]
        vectors N(0, 0.02), the query slots N(0, ``slot_init_std``) (drawn in this order, so a seed gives the
        same model as before the parts were modules)."""
        for name, module in self.named_modules():
            if name.startswith("text.bert"):
                continue
            if isinstance(module, (nn.Linear, nn.Embedding)):
                nn.init.normal_(module.weight, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)
        for param in (self.local_tokens.stop, self.global_tokens.stop):
            nn.init.normal_(param, std=0.02)
        for param in self.interaction.slots():
            nn.init.normal_(param, std=self.config.slot_init_std)

    # ---- encoders -------------------------------------------------------------------------------
    def encode_text(self, txt_ids, txt_mask):
        """``[B,L] long, [B,L] bool -> [B,L,d]`` (once per episode)."""
        return self.text(txt_ids, txt_mask)

    def encode_panorama(self, view_feats, view_loc, nav_types, view_mask):
        """``[B,V,D], [B,V,7], [B,V] long, [B,V] bool -> [B,V,d]``."""
        return self.pano(view_feats, view_loc, nav_types, view_mask)

    # ---- one decision step ----------------------------------------------------------------------
    def forward(self, x: NavInputs, return_attentions: bool = False) -> NavOutputs:
        """One decision step of every agent in the batch (``NavInputs`` -> ``NavOutputs``)."""
        attn: dict | None = {} if return_attentions else None
        local, local_mask = self.local_tokens(x.view_embeds, x.view_mask, x.local_pos)
        glob, global_mask = self.global_tokens(x.gmap_embeds, x.gmap_mask, x.gmap_step_ids, x.gmap_pos)
        step = self.interaction(x, local, local_mask, glob, global_mask, attn)
        global_scores, local_scores, fused, fused_mask, local_valid = self.fusion(
            x, step.local, local_mask, step.glob, global_mask, step.bonus
        )
        obj_scores, obj_mask = self.grounding(x, step.local, step.bonus)
        return NavOutputs(
            global_logits=global_scores.masked_fill(~fused_mask, MASK_VALUE),
            local_logits=local_scores.masked_fill(~local_valid, MASK_VALUE),
            fused_logits=fused.masked_fill(~fused_mask, MASK_VALUE),
            fused_mask=fused_mask,
            local_mask=local_valid,
            obj_logits=obj_scores.masked_fill(~obj_mask, MASK_VALUE),
            obj_mask=obj_mask,
            q_local=step.q_local,
            q_global=step.q_global,
            state=step.state,
            attentions=attn,
        )

    def navigate(self, x: NavInputs, return_attentions: bool = False) -> NavOutputs:
        """``forward`` through ``__call__`` (hooks apply)."""
        return self(x, return_attentions=return_attentions)

    # ---- persistence ----------------------------------------------------------------------------
    @staticmethod
    def upgrade_state_dict(tensors: dict) -> dict:
        """Tensor names of a checkpoint written before the parts were modules, renamed by ``LEGACY_KEYS``
        (names already current, ``text.*`` and ``pano.*`` pass unchanged)."""
        out = {}
        for name, tensor in tensors.items():
            first, _, rest = name.partition(".")
            new = LEGACY_KEYS.get(first)
            out[f"{new}.{rest}" if new and rest else new or name] = tensor
        return out

    def save_pretrained(self, directory, share_text: bool = False) -> None:
        save_pretrained(self, directory, share_text=share_text)

    @classmethod
    def from_pretrained(cls, directory, map_location="cpu") -> "Navigator":
        return load_pretrained(cls, directory, map_location=map_location)
