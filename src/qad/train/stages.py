"""Step functions of the training stages, all run by the one Trainer loop.

- ``finetune``: imitation / DAgger (Trainer.finetune_step).
- ``pretrain``: MLM + SAP on expert trajectories (pretrain.Pretrainer).
- ``distill-pretrain``: the student's pretraining losses + NTD (unit weight) against a frozen teacher.
- ``distill``: the student's imitation/DAgger loss + distill_weight * (alpha NTD + (1 - alpha) KL), the
  frozen teacher scoring exactly the states of the student's rollouts.

In both distillation stages the teacher's outputs on teacher-forced states (every distill-pretrain prefix, the
teacher-forced rollouts of distill) come from a ``teacher_cache.TeacherCache`` after their first computation
(``TrainConfig.teacher_cache``; off: the teacher runs every iteration); sampled (DAgger) rollouts and MAGIC-style
distillation run the teacher online.
"""

from __future__ import annotations

import torch

from ..agent.envs import env_for
from ..agent.rollout import encode_instructions
from .distill import QueryProjection, distillation_terms, magic_terms
from .losses import finetune_rollouts, own_loss
from .pretrain import PrefixStates, Pretrainer, build_heads
from .teacher_cache import TeacherCache, episode_key, for_trainer


def freeze(model):
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def projection_for(student, teacher) -> dict:
    """A QueryProjection when the student's width differs from the teacher's (trained with the student)."""
    d_s, d_t = student.config.hidden_size, teacher.config.hidden_size
    return {} if d_s == d_t else {"query_projection": QueryProjection(d_s, d_t)}


def pretrain_step_factory(teacher=None, cache_dtype=torch.float16):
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
            states = PrefixStates(env_for(trainer.data, trainer.cfg.max_steps, trainer.model, teacher))
            proj = trainer.extra_modules["query_projection"] if "query_projection" in trainer.extra_modules else None
            branches = trainer.cfg.ntd_branches
            cache = for_trainer(trainer, teacher, "distill-pretrain", cache_dtype)

            def teacher_at(out, batch, cut, ids, mask, active):
                """The teacher's outputs at the cut states: online, or cached per (episode, cut) where it can."""
                if cache is None:
                    with torch.no_grad():
                        return states(teacher, batch, cut, teacher.encode_text(ids, mask), mask)[0]
                names = [f"{episode_key(ep)}@{c}" for ep, c in zip(batch, cut)]
                entries = cache.fetch(names)
                miss = [b for b, e in enumerate(entries) if e is None]
                if len(miss) == len(batch):  # all new: the online outputs themselves, stored
                    with torch.no_grad():
                        t_out = states(teacher, batch, cut, teacher.encode_text(ids, mask), mask)[0]
                    cache.store_rows(names, t_out, list(range(len(batch))))
                    return t_out
                if miss:  # the teacher on the new ones only
                    sub = [batch[b] for b in miss]
                    s_ids, s_mask = encode_instructions(sub, trainer.data.tokenizer, ids.device)
                    with torch.no_grad():
                        t_sub = states(teacher, sub, [cut[b] for b in miss], teacher.encode_text(s_ids, s_mask), s_mask)
                    cache.store_rows([names[b] for b in miss], t_sub[0], list(range(len(miss))))
                    entries = [cache.get(name) for name in names]
                return TeacherCache.step(entries, 0, out, active, ids.device)  # type: ignore[arg-type]

            def extra(out, inputs, batch, cut, ids, mask):
                active = torch.ones(len(batch), dtype=torch.bool, device=ids.device)
                t_out = teacher_at(out, batch, cut, ids, mask, active)
                ntd, _ = distillation_terms(
                    [(out, active)], [(t_out, active)], trainer.cfg.ntd_weighting, branches, proj
                )
                ntd = ntd.mean() / (out.q_local.shape[-1] if trainer.cfg.ntd_per_dim else 1)
                return ntd, {"loss_ntd": float(ntd.detach()), **(cache.stats() if cache is not None else {})}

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


def distill_step_factory(teacher, cache_dtype=torch.float16):
    def factory(trainer):
        cfg, model = trainer.cfg, trainer.model
        proj = trainer.extra_modules["query_projection"] if "query_projection" in trainer.extra_modules else None
        magic = cfg.distill_method == "magic"
        online = "MAGIC-style distillation reads the teacher's attention maps" if magic else None
        cache = for_trainer(trainer, teacher, "distill", cache_dtype, online)

        def step(batch, it):
            n = len(batch) * trainer.world
            loss: torch.Tensor | float = 0.0
            logs: dict = {}
            txt = model.encode_text(*encode_instructions(batch, trainer.data.tokenizer, trainer.device))
            names = [episode_key(ep) for ep in batch] if cache is not None else []
            found: dict = {}

            def followers(mode):  # the teacher-forced rollout skips the teacher when every episode is cached
                if cache is None or mode != "teacher":
                    return [teacher]
                entries = cache.fetch(names)
                found["teacher"] = None if any(e is None for e in entries) else entries
                return [teacher] if found["teacher"] is None else []

            for mode, weight, res in finetune_rollouts(trainer, batch, it, txt, followers=followers, attentions=magic):
                own = own_loss(trainer, res, len(batch), mode, logs)
                entries = found.pop(mode, None)
                if entries is not None:
                    t_steps = [
                        (TeacherCache.step(entries, k, s.outputs, s.active, trainer.device), s.active)
                        for k, s in enumerate(res.steps)
                    ]
                else:
                    t_steps = [(s.follower_outputs[0], s.active) for s in res.steps]
                    if cache is not None and mode == "teacher":
                        cache.store_rollout(names, t_steps)
                if cache is not None:
                    logs.update(cache.stats())
                if magic:
                    attn, feat, logit = magic_terms([(s.outputs, s.active) for s in res.steps], t_steps, proj)
                    ld = (attn.sum() + feat.sum() + logit.sum()) / n * trainer.world
                    loss = loss + weight * (own + cfg.distill_weight * ld)
                    logs[f"magic_{mode}"] = float(ld.detach())
                    continue
                ntd, kl = distillation_terms(
                    [(s.outputs, s.active) for s in res.steps],
                    t_steps,
                    cfg.ntd_weighting,
                    cfg.ntd_branches if cfg.use_ntd else (),
                    proj,
                    obj_kl=cfg.distill_obj_kl,
                )
                width = 1
                if cfg.ntd_per_dim and cfg.use_ntd:
                    q_t = t_steps[0][0].q_local
                    assert q_t is not None  # distillation_terms refuses a teacher without query slots
                    width = q_t.shape[-1]
                ld, ntd, kl = distill_objective(cfg, ntd, kl, n / trainer.world, width)
                loss = loss + weight * (own + cfg.distill_weight * ld)
                logs.update({f"ntd_{mode}": float(ntd.detach()), f"kl_{mode}": float(kl.detach())})
            return loss, logs

        return step

    return factory
