"""Step functions of the training stages, all run by the one Trainer loop.

- ``finetune``: imitation / DAgger (Trainer.finetune_step).
- ``pretrain``: MLM + SAP on expert trajectories (pretrain.Pretrainer).
- ``distill-pretrain``: the student's pretraining losses + NTD (unit weight) against a frozen teacher.
- ``distill``: the student's imitation/DAgger loss + distill_weight * (alpha NTD + (1 - alpha) KL), the
  frozen teacher scoring exactly the states of the student's rollouts.
"""

from __future__ import annotations

import torch

from ..agent.rollout import encode_instructions
from ..env.env import NavEnv
from .distill import QueryProjection, distillation_terms, magic_terms
from .losses import finetune_rollouts, own_loss
from .pretrain import PrefixStates, Pretrainer, build_heads


def freeze(model):
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def projection_for(student, teacher) -> dict:
    """A QueryProjection when the student's width differs from the teacher's (trained with the student)."""
    d_s, d_t = student.config.hidden_size, teacher.config.hidden_size
    return {} if d_s == d_t else {"query_projection": QueryProjection(d_s, d_t)}


def pretrain_step_factory(teacher=None):
    def factory(trainer):
        heads = trainer.extra_modules["heads"]
        pre = Pretrainer(
            trainer.model,
            heads,
            trainer.env,
            trainer.data.tokenizer,
            trainer.cfg.pretrain_tasks,
            trainer.cfg.mask_prob,
            trainer.cfg.seed,
        )
        extra = None
        if teacher is not None:
            states = PrefixStates(
                NavEnv(trainer.data.graphs, trainer.data.features, trainer.cfg.max_steps, objects=trainer.data.objects)
            )
            proj = trainer.extra_modules["query_projection"] if "query_projection" in trainer.extra_modules else None
            branches = trainer.cfg.ntd_branches

            def extra(out, inputs, batch, cut, ids, mask):
                with torch.no_grad():
                    t_out = states(teacher, batch, cut, teacher.encode_text(ids, mask), mask)[0]
                active = torch.ones(len(batch), dtype=torch.bool, device=ids.device)
                ntd, _ = distillation_terms(
                    [(out, active)], [(t_out, active)], trainer.cfg.ntd_weighting, branches, proj
                )
                ntd = ntd.mean() / (out.q_local.shape[-1] if trainer.cfg.ntd_per_dim else 1)
                return ntd, {"loss_ntd": float(ntd.detach())}

        return lambda batch, it: pre.step(batch, it, extra)

    return factory


def pretrain_modules(model, teacher=None) -> dict:
    mods = {"heads": build_heads(model)}
    if teacher is not None:
        mods.update(projection_for(model, teacher))
    return mods


def distill_objective(cfg, ntd, kl, episodes: float, width: int = 1):
    """``L_D = alpha * NTD + (1 - alpha) * KL`` from the per-episode sums ``ntd``/``kl`` ``[B]`` (``ntd`` None
    without NTD): each averaged over ``episodes``, NTD divided by the query ``width`` (1: the paper's raw sum;
    ``ntd_per_dim`` passes d). Returns ``(L_D, NTD, KL)``."""
    ntd = ntd.sum() / episodes / width if torch.is_tensor(ntd) else torch.zeros(())
    kl = kl.sum() / episodes
    return cfg.distill_alpha * ntd * cfg.use_ntd + (1 - cfg.distill_alpha) * kl * cfg.use_kl, ntd, kl


def distill_step_factory(teacher):
    def factory(trainer):
        cfg, model = trainer.cfg, trainer.model
        proj = trainer.extra_modules["query_projection"] if "query_projection" in trainer.extra_modules else None

        def step(batch, it):
            n = len(batch) * trainer.world
            loss: torch.Tensor | float = 0.0
            logs: dict = {}
            txt = model.encode_text(*encode_instructions(batch, trainer.data.tokenizer, trainer.device))
            magic = cfg.distill_method == "magic"
            for mode, weight, res in finetune_rollouts(trainer, batch, it, txt, followers=[teacher], attentions=magic):
                own = own_loss(trainer, res, len(batch), mode, logs)
                if magic:
                    attn, feat, logit = magic_terms(
                        [(s.outputs, s.active) for s in res.steps],
                        [(s.follower_outputs[0], s.active) for s in res.steps],
                        proj,
                    )
                    ld = (attn.sum() + feat.sum() + logit.sum()) / n * trainer.world
                    loss = loss + weight * (own + cfg.distill_weight * ld)
                    logs[f"magic_{mode}"] = float(ld.detach())
                    continue
                ntd, kl = distillation_terms(
                    [(s.outputs, s.active) for s in res.steps],
                    [(s.follower_outputs[0], s.active) for s in res.steps],
                    cfg.ntd_weighting,
                    cfg.ntd_branches if cfg.use_ntd else (),
                    proj,
                    obj_kl=cfg.distill_obj_kl,
                )
                width = res.steps[0].follower_outputs[0].q_local.shape[-1] if cfg.ntd_per_dim and cfg.use_ntd else 1
                ld, ntd, kl = distill_objective(cfg, ntd, kl, n / trainer.world, width)
                loss = loss + weight * (own + cfg.distill_weight * ld)
                logs.update({f"ntd_{mode}": float(ntd.detach()), f"kl_{mode}": float(kl.detach())})
            return loss, logs

        return step

    return factory
