"""The instruction encoder (a pretrained BERT, truncated) and the panorama encoder."""

from __future__ import annotations

import torch
from torch import nn

from ..errors import ConfigError
from .config import NavigatorConfig
from .layers import Block, Dropout, key_bias

LOC_DIM = 7  # [sin h, cos h, sin e, cos e] relative to the agent + box [h/H, w/W, area] (ones for views)
NAV_TYPES = 3  # 0 non-candidate view, 1 candidate view, 2 object


# Plain-matmul attention: on CPU under bfloat16 autocast the instruction encoder's forward and backward run
# ~30% faster than with SDPA's flash kernel (research/profile_step.py, docs/journal/r2r.md).
TEXT_ATTENTION = "eager"


def build_text_backbone(name_or_path: str | None, num_layers: int, pretrained: bool):
    """A BertModel with its first ``num_layers`` layers, pretrained or randomly initialised; no pooler."""
    from transformers import AutoConfig, AutoModel

    from ..data.text import load_text_encoder, resolve_encoder_dir

    if pretrained:
        backbone = load_text_encoder(name_or_path, num_layers, attn_implementation=TEXT_ATTENTION)
    else:
        path = resolve_encoder_dir(name_or_path)
        bert_config = AutoConfig.from_pretrained(str(path), local_files_only=True)
        if not 0 <= num_layers <= bert_config.num_hidden_layers:
            raise ConfigError(f"{path}: has {bert_config.num_hidden_layers} layers, cannot keep {num_layers}")
        bert_config.num_hidden_layers = num_layers
        backbone = AutoModel.from_config(bert_config, attn_implementation=TEXT_ATTENTION)
    backbone.pooler = None  # unused: it would only add parameters that never get a gradient
    return backbone


class TextEncoder(nn.Module):
    """``(txt_ids [B,L] long, txt_mask [B,L] bool) -> [B,L,d]``; a Linear maps BERT's width to d."""

    def __init__(self, config: NavigatorConfig):
        super().__init__()
        self.bert = build_text_backbone(config.text_encoder, config.text_layers, config.text_init)
        self.frozen = config.text_frozen
        if self.frozen:  # no gradient, no dropout: a fixed feature extractor (``proj`` still trains)
            self.bert.requires_grad_(False)
            self.bert.eval()
        width = int(self.bert.config.hidden_size)
        self.proj = nn.Linear(width, config.hidden_size) if width != config.hidden_size else nn.Identity()

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.bert.eval()
        return self

    @property
    def word_embeddings(self) -> nn.Embedding:
        return self.bert.embeddings.word_embeddings

    def forward(self, txt_ids, txt_mask):
        hidden = self.bert(input_ids=txt_ids, attention_mask=txt_mask.long()).last_hidden_state
        return self.proj(hidden)


class PanoramaEncoder(nn.Module):
    """Per token ``LN(W_img f) + LN(W_loc loc) + nav-type``, LN, dropout, then ``pano_layers`` blocks.

    ``(view_feats [B,V,D], view_loc [B,V,7], nav_types [B,V], view_mask [B,V]) -> [B,V,d]`` with
    ``D = config.feat_dim``; object tokens (nav type 2) use their own projection when obj_feat_dim > 0.
    """

    def __init__(self, config: NavigatorConfig):
        super().__init__()
        d = config.hidden_size
        self.img_dim, self.obj_dim, self.feat_dim = config.img_feat_dim, config.obj_feat_dim, config.feat_dim
        self.feat_dropout = Dropout(config.feat_dropout)
        self.img_proj = nn.Sequential(nn.Linear(config.img_feat_dim, d), nn.LayerNorm(d))
        self.obj_proj = nn.Sequential(nn.Linear(config.obj_feat_dim, d), nn.LayerNorm(d)) if self.obj_dim else None
        self.loc_proj = nn.Sequential(nn.Linear(LOC_DIM, d), nn.LayerNorm(d))
        self.nav_type = nn.Embedding(NAV_TYPES, d)
        self.norm = nn.LayerNorm(d)
        self.dropout = Dropout(config.dropout)
        self.layers = nn.ModuleList(
            Block(d, config.num_heads, config.dropout, self_attn=True, ffn_mult=config.ffn_mult)
            for _ in range(config.pano_layers)
        )
        self.final_norm = nn.LayerNorm(d)

    def forward(self, view_feats, view_loc, nav_types, view_mask):
        if view_feats.shape[-1] != self.feat_dim or view_loc.shape[-1] != LOC_DIM:
            raise ConfigError(
                f"panorama inputs have widths {view_feats.shape[-1]} and {view_loc.shape[-1]}, "
                f"the config expects {self.feat_dim} (view_feats) and {LOC_DIM} (view_loc)"
            )
        feats = self.feat_dropout(view_feats)
        x = self.img_proj(feats[..., : self.img_dim])
        if self.obj_proj is not None:
            is_obj = (nav_types == 2).unsqueeze(-1)
            x = torch.where(is_obj, self.obj_proj(feats[..., : self.obj_dim]), x)
        x = self.dropout(self.norm(x + self.loc_proj(view_loc) + self.nav_type(nav_types)))
        bias = key_bias(view_mask)
        for layer in self.layers:
            x, _ = layer(x, self_bias=bias)
        return self.final_norm(x)
