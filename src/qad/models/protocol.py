"""The paper's efficiency protocol as tensors: random, well-formed inputs of one decision step (what
``qad.eval.efficiency`` measures and ``qad.export.onnx`` traces and checks against)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .encoders import LOC_DIM
from .navigator import GLOBAL_POS_DIM, LOCAL_POS_DIM, NavInputs

PANO_VIEWS = 36


@dataclass
class ProtocolInputs:
    """Random, well-formed tensors of one step; ``nav_inputs(txt_embeds, view_embeds)`` completes them."""

    txt_ids: torch.Tensor  # [B,L] long
    txt_mask: torch.Tensor  # [B,L] bool
    view_feats: torch.Tensor  # [B,V,D]
    view_loc: torch.Tensor  # [B,V,7]
    nav_types: torch.Tensor  # [B,V] long
    view_mask: torch.Tensor  # [B,V] bool
    local_pos: torch.Tensor  # [B,V,14]
    cand_gmap_idx: torch.Tensor  # [B,V] long
    gmap_embeds: torch.Tensor  # [B,N,d]
    gmap_mask: torch.Tensor  # [B,N] bool
    gmap_visited: torch.Tensor  # [B,N] bool
    gmap_step_ids: torch.Tensor  # [B,N] long
    gmap_pos: torch.Tensor  # [B,N,7]
    gmap_dists: torch.Tensor  # [B,N,N]

    def nav_inputs(self, txt_embeds, view_embeds) -> NavInputs:
        return NavInputs(
            txt_embeds=txt_embeds,
            txt_mask=self.txt_mask,
            view_embeds=view_embeds,
            view_mask=self.view_mask,
            nav_types=self.nav_types,
            local_pos=self.local_pos,
            cand_gmap_idx=self.cand_gmap_idx,
            gmap_embeds=self.gmap_embeds,
            gmap_mask=self.gmap_mask,
            gmap_visited=self.gmap_visited,
            gmap_step_ids=self.gmap_step_ids,
            gmap_pos=self.gmap_pos,
            gmap_dists=self.gmap_dists,
        )


def make_protocol_inputs(
    config, batch: int, txt_len: int = 44, n_cand: int = 3, n_visited: int = 6, seed: int = 0
) -> ProtocolInputs:
    """Inputs of the paper's protocol: V = 36 tokens (candidates first), N = 1 + n_visited + n_cand.

    Map layout: [STOP], visited nodes 1..n_visited (the last one is the current node), then the
    frontier nodes, which are the current candidates.
    """
    gen = torch.Generator().manual_seed(seed)
    d, n_nodes = config.hidden_size, 1 + n_visited + n_cand
    vocab = 30522
    txt_ids = torch.randint(1000, vocab, (batch, txt_len), generator=gen)
    nav_types = torch.zeros(batch, PANO_VIEWS, dtype=torch.long)
    nav_types[:, :n_cand] = 1
    cand_gmap_idx = torch.zeros(batch, PANO_VIEWS, dtype=torch.long)
    cand_gmap_idx[:, :n_cand] = torch.arange(1 + n_visited, n_nodes)
    angles = torch.rand(batch, PANO_VIEWS, 2, generator=gen) * 6.2832 - 3.1416
    ang_feat = torch.stack([angles[..., 0].sin(), angles[..., 0].cos(), angles[..., 1].sin(), angles[..., 1].cos()], -1)
    view_loc = torch.cat([ang_feat, torch.ones(batch, PANO_VIEWS, LOC_DIM - 4)], dim=-1)
    local_pos = torch.rand(batch, PANO_VIEWS, LOCAL_POS_DIM, generator=gen)
    local_pos[:, n_cand:, 7:] = 0
    visited = torch.zeros(batch, n_nodes, dtype=torch.bool)
    visited[:, 1 : 1 + n_visited] = True
    step_ids = torch.zeros(batch, n_nodes, dtype=torch.long)
    step_ids[:, 1 : 1 + n_visited] = torch.arange(1, n_visited + 1)
    gmap_pos = torch.rand(batch, n_nodes, GLOBAL_POS_DIM, generator=gen)
    gmap_pos[:, 0] = 0
    dists = torch.rand(batch, n_nodes, n_nodes, generator=gen) * 10
    dists = (dists + dists.transpose(1, 2)) / 2 * (1 - torch.eye(n_nodes))
    dists[:, 0, :] = 0
    dists[:, :, 0] = 0
    return ProtocolInputs(
        txt_ids=txt_ids,
        txt_mask=torch.ones(batch, txt_len, dtype=torch.bool),
        view_feats=torch.randn(batch, PANO_VIEWS, config.feat_dim, generator=gen),
        view_loc=view_loc,
        nav_types=nav_types,
        view_mask=torch.ones(batch, PANO_VIEWS, dtype=torch.bool),
        local_pos=local_pos,
        cand_gmap_idx=cand_gmap_idx,
        gmap_embeds=torch.randn(batch, n_nodes, d, generator=gen),
        gmap_mask=torch.ones(batch, n_nodes, dtype=torch.bool),
        gmap_visited=visited,
        gmap_step_ids=step_ids,
        gmap_pos=gmap_pos,
        gmap_dists=dists,
    )
