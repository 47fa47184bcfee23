"""Proxy-task pretraining on expert trajectories: MLM, SAP (and OG for goal-oriented data).

A batch is built from the reference paths without stepping agents one at a time: each episode is cut
at a random step t, the environment walks every agent along its prefix in one batched pass, all the
prefix panoramas are encoded in one call, the maps are filled, and one ``navigate`` call scores the
state at step t.
- SAP: the next reference node (STOP at the goal); CE on the fused, global and local scores.
- MLM: 15% of the instruction's tokens masked (80% [MASK], 10% random, 10% kept); the masked text
  attends to the navigator's state at step t (F*, or the branch tokens for the dense variant) and a
  head tied to the word embeddings predicts the tokens.
- OG: CE over the object tokens at the goal viewpoint for the target object (when the data has one).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..agent.map import TopoMap, pano_batch
from ..agent.rollout import IGNORE, encode_instructions, nav_inputs
from ..data.annotations import Episode
from ..env.env import NavEnv


class MLMHead(nn.Module):
    """Masked-token prediction: text ``[B,L,d]`` cross-attends to a memory ``[B,M,d]``; tied output."""

    tied_embeddings: nn.Embedding  # set with object.__setattr__: not registered as a submodule

    def __init__(self, d_model: int, num_heads: int, word_embeddings: nn.Embedding):
        super().__init__()
        self.attn = nn.MultiheadAttention(d_model, num_heads, batch_first=True)
        self.norm1 = nn.LayerNorm(d_model)
        self.transform = nn.Sequential(
            nn.Linear(d_model, word_embeddings.embedding_dim), nn.GELU(), nn.LayerNorm(word_embeddings.embedding_dim)
        )
        object.__setattr__(self, "tied_embeddings", word_embeddings)  # tied, owned by the navigator
        self.bias = nn.Parameter(torch.zeros(word_embeddings.num_embeddings))

    def forward(self, text: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor | None = None):
        attended, _ = self.attn(text, memory, memory, key_padding_mask=None if memory_mask is None else ~memory_mask)
        h = self.norm1(text + attended)
        return self.transform(h) @ self.tied_embeddings.weight.t() + self.bias


def mask_tokens(ids: torch.Tensor, mask: torch.Tensor, tokenizer, prob: float, gen: torch.Generator):
    """BERT masking of real tokens (not [CLS]/[SEP]/pad); at least one per row. Returns (ids, labels)."""
    special = (ids == tokenizer.cls_id) | (ids == tokenizer.sep_id) | ~mask
    rand = torch.rand(ids.shape, generator=gen)
    chosen = (rand < prob) & ~special
    for b in range(ids.shape[0]):
        if not chosen[b].any():
            cand = (~special[b]).nonzero().flatten()
            if len(cand):
                chosen[b, cand[torch.randint(len(cand), (1,), generator=gen)]] = True
    labels = torch.where(chosen, ids, torch.full_like(ids, IGNORE))
    roll = torch.rand(ids.shape, generator=gen)
    out = ids.clone()
    out[chosen & (roll < 0.8)] = tokenizer.mask_id
    random_tok = torch.randint(1996, min(29611, tokenizer.vocab_size), ids.shape, generator=gen)
    swap = chosen & (roll >= 0.8) & (roll < 0.9)
    out[swap] = random_tok[swap]
    return out, labels


class PrefixStates:
    """The navigator's state at step t of each episode's reference path (see module docstring)."""

    def __init__(self, env: NavEnv):
        self.env = env

    def __call__(self, model, episodes: list[Episode], cut: list[int], txt_embeds, txt_mask):
        env = self.env
        obs = env.reset(episodes)
        prefix_obs = [[o] for o in obs]
        paths = [[a.graph.index[v] for v in ep.path] for a, ep in zip(env.agents, episodes)]
        for k in range(max(cut)):
            targets = [p[k + 1] if k < t else None for p, t in zip(paths, cut)]
            obs = env.step(targets)
            for b, t in enumerate(cut):
                if k < t:
                    prefix_obs[b].append(obs[b])
        flat = [o for seq in prefix_obs for o in seq]
        pano = pano_batch(flat, device=txt_mask.device, feat_dim=model.config.feat_dim)
        embeds = model.encode_panorama(pano.feats, pano.loc, pano.nav_types, pano.mask)
        maps, row = [], 0
        last_rows = []
        for b, seq in enumerate(prefix_obs):
            m = TopoMap(env.agents[b].graph, paths[b][0])
            for k, o in enumerate(seq):
                nv, nc = pano.n_views[row], len(pano.cand_nodes[row])
                m.update(o.index, k, embeds[row, :nv].mean(0), pano.cand_nodes[row], embeds[row, :nc])
                row += 1
            last_rows.append(row - 1)
            maps.append(m)
        last_obs = [seq[-1] for seq in prefix_obs]
        last_pano = pano_batch(last_obs, device=txt_mask.device, feat_dim=model.config.feat_dim)
        sel = torch.tensor(last_rows, device=embeds.device)
        view_embeds = embeds[sel, : last_pano.mask.shape[1]]  # the same tokens, encoded in the big batch
        inputs, gb = nav_inputs(txt_embeds, txt_mask, view_embeds, last_pano, maps, last_obs)
        out = model.navigate(inputs)
        # SAP labels: global row of the next reference node (0 = STOP); local = candidate token + 1
        g_lab, l_lab = [], []
        for b, t in enumerate(cut):
            if t + 1 >= len(paths[b]):
                g_lab.append(0)
                l_lab.append(0)
            else:
                nxt = paths[b][t + 1]
                g_lab.append(gb.nodes[b].index(nxt) + 1)
                l_lab.append(last_pano.cand_nodes[b].index(nxt) + 1)
        dev = embeds.device
        self.last_pano = last_pano
        return out, inputs, torch.tensor(g_lab, device=dev), torch.tensor(l_lab, device=dev)

    def object_labels(self, episodes: list[Episode], cut: list[int]) -> torch.Tensor:
        """OG labels of the last call: the target's token index where the cut is the path's end, else IGNORE."""
        pano, labels = self.last_pano, []
        for b, (ep, t) in enumerate(zip(episodes, cut)):
            ids = pano.obj_ids[b]
            if ep.obj_id is not None and t == len(ep.path) - 1 and ep.obj_id in ids:
                labels.append(pano.n_views[b] + ids.index(ep.obj_id))
            else:
                labels.append(IGNORE)
        return torch.tensor(labels, device=pano.mask.device)


class Pretrainer:
    """The pretraining step: ``step(batch, it) -> (loss, logs)`` for the shared Trainer loop."""

    def __init__(
        self,
        model,
        heads: nn.ModuleDict,
        env: NavEnv,
        tokenizer,
        tasks: dict[str, float],
        mask_prob: float = 0.15,
        seed: int = 0,
    ):
        self.model, self.heads, self.tokenizer = model, heads, tokenizer
        self.tasks = {k: float(v) for k, v in tasks.items() if v > 0}
        self.mask_prob = mask_prob
        self.states = PrefixStates(env)
        self.gen = torch.Generator().manual_seed(seed + 7)
        self.rng = np.random.default_rng(seed + 11)

    def step(self, batch: list[Episode], it: int, extra=None):
        model = self.model
        cut = [int(self.rng.integers(0, len(ep.path))) for ep in batch]
        ids, mask = encode_instructions(batch, self.tokenizer, next(model.parameters()).device)
        txt = model.encode_text(ids, mask)
        out, inputs, g_lab, l_lab = self.states(model, batch, cut, txt, mask)
        logs: dict = {}
        loss: torch.Tensor | float = 0.0
        if "sap" in self.tasks:
            sap = (
                F.cross_entropy(out.fused_logits, g_lab)
                + F.cross_entropy(out.global_logits, g_lab)
                + F.cross_entropy(out.local_logits, l_lab)
            )
            loss = loss + self.tasks["sap"] * sap
            logs["loss_sap"] = float(sap.detach())
            logs["acc_sap"] = float((out.fused_logits.argmax(-1) == g_lab).float().mean())
        if "mlm" in self.tasks:
            m_ids, labels = mask_tokens(ids.cpu(), mask.cpu(), self.tokenizer, self.mask_prob, self.gen)
            m_txt = model.encode_text(m_ids.to(ids.device), mask)
            if out.state is not None:
                memory, mem_mask = out.state, None
            else:
                memory = torch.cat([inputs.view_embeds, inputs.gmap_embeds], 1)
                mem_mask = torch.cat([inputs.view_mask, inputs.gmap_mask], 1)
            logits = self.heads["mlm"](m_txt, memory, mem_mask)
            mlm = F.cross_entropy(logits.flatten(0, 1), labels.to(ids.device).flatten(), ignore_index=IGNORE)
            loss = loss + self.tasks["mlm"] * mlm
            logs["loss_mlm"] = float(mlm.detach())
        if "og" in self.tasks:
            og_labels = self.states.object_labels(batch, cut)
            if bool((og_labels != IGNORE).any()):
                og = F.cross_entropy(out.obj_logits, og_labels, ignore_index=IGNORE)
                loss = loss + self.tasks["og"] * og
                logs["loss_og"] = float(og.detach())
        if extra is not None:
            add, extra_logs = extra(out, inputs, batch, cut, ids, mask)
            loss = loss + add
            logs.update(extra_logs)
        return loss, logs


def build_heads(model) -> nn.ModuleDict:
    cfg = model.config
    return nn.ModuleDict({"mlm": MLMHead(cfg.hidden_size, cfg.num_heads, model.text.word_embeddings)})
