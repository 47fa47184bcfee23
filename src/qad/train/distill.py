"""Navigation-aware Token-adaptive Distillation (NTD) and policy KL (paper, "Distill").

For one branch and step, with teacher/student queries ``q_t, q_s`` of shape ``[B, K, d]``:
``S = norm(q_t) norm(q_s)^T`` (K x K), ``m = diag(S)``, ``s = 1 - sigmoid(m)``, weights
``w = s / (sum_k s + eps)`` (no gradient), and ``NTD = sum_k w_k ||q_s[k] - q_t[k]||^2``.
Summed over the steps of an episode and both branches; averaged over episodes.

Teacher and student queries must have the same width: a student narrower than its teacher gets a
learned linear projection of its queries (``QueryProjection``), applied before both the weights and
the distance; it is trained with the student and dropped at export.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import ConfigError

MASK_VALUE = -1e6


def ntd_weights(
    q_teacher: torch.Tensor, q_student: torch.Tensor, eps: float = 1e-6, weighting: str = "adaptive"
) -> torch.Tensor:
    """Slot weights ``[B, K]`` summing to ~1 per row: poorly aligned slots weigh more (no gradient)."""
    with torch.no_grad():
        if weighting == "uniform":
            k = q_teacher.shape[-2]
            return torch.full(q_teacher.shape[:-1], 1.0 / k, device=q_teacher.device, dtype=q_teacher.dtype)
        if weighting != "adaptive":
            raise ConfigError(f"unknown NTD weighting {weighting!r} (adaptive or uniform)")
        m = (F.normalize(q_teacher, dim=-1) * F.normalize(q_student, dim=-1)).sum(-1)  # diag(S)
        s = 1.0 - torch.sigmoid(m)
        return s / (s.sum(-1, keepdim=True) + eps)


def ntd_loss(
    q_teacher: torch.Tensor, q_student: torch.Tensor, weighting: str = "adaptive", active: torch.Tensor | None = None
) -> torch.Tensor:
    """Weighted squared L2 between same-index slots, summed over slots: ``[B]`` (0 where not active)."""
    if q_teacher.shape != q_student.shape:
        raise ConfigError(
            f"teacher queries {tuple(q_teacher.shape)} and student queries "
            f"{tuple(q_student.shape)} differ: use a QueryProjection or equal K and width"
        )
    q_teacher = q_teacher.detach()
    w = ntd_weights(q_teacher, q_student, weighting=weighting)
    per = (w * (q_student - q_teacher).pow(2).sum(-1)).sum(-1)
    return per if active is None else per * active.to(per.dtype)


def teacher_mismatch(teacher, student, branches, views: int, objects: int | None) -> str | None:
    """Why the model config ``teacher`` cannot teach ``student`` (NavigatorConfigs) by NTD over ``branches`` and
    policy KL on the student's data, or None: the teacher reads the student's features (``views`` and ``objects``
    wide, the widths the student's model will read; ``objects`` None: no object features to compare), and NTD
    pairs slot k of the teacher with slot k of the student (both have queries, as many of each branch)."""
    if teacher.img_feat_dim != views:
        return (
            f"the teacher reads view features {teacher.img_feat_dim} wide and the student {views}: the teacher "
            f"scores the student's states, so both read one width (give the student img_feat_dim "
            f"{teacher.img_feat_dim})"
        )
    if objects is not None and (teacher.obj_feat_dim or teacher.img_feat_dim) != objects:
        return (
            f"the teacher reads object features {teacher.obj_feat_dim or teacher.img_feat_dim} wide and the student "
            f"{objects}: both read one width (give the student obj_feat_dim {teacher.obj_feat_dim or views})"
        )
    for branch in branches:
        for who, cfg in (("teacher", teacher), ("student", student)):
            if cfg.interaction == "dense" or not cfg.use_nqg:
                variant = "the dense variant" if cfg.interaction == "dense" else "use_nqg false"
                return (
                    f"NTD needs {branch} navigable queries from both teacher and student, and the {who} has none "
                    f"({variant}): distil by policy KL alone (--no-ntd --pretrain-iters 0) or choose a {who} with "
                    f"queries"
                )
        field = f"num_{branch}_queries"
        if getattr(teacher, field) != getattr(student, field):
            return (
                f"NTD pairs each of the teacher's {getattr(teacher, field)} {branch} queries with the student's of "
                f"the same index, and the student has {getattr(student, field)}: give the student {field} "
                f"{getattr(teacher, field)}"
            )
    return None


def policy_kl(
    teacher_logits: torch.Tensor,
    student_logits: torch.Tensor,
    valid: torch.Tensor,
    active: torch.Tensor | None = None,
    temperature: float = 1.0,
) -> torch.Tensor:
    """``KL(pi_T || pi_S)`` over the valid actions ``[B, A]``: ``[B]``, finite under any masking."""
    t = teacher_logits.detach().float().masked_fill(~valid, MASK_VALUE) / temperature
    s = student_logits.float().masked_fill(~valid, MASK_VALUE) / temperature
    p_t = torch.softmax(t, -1)
    kl = (p_t * (torch.log_softmax(t, -1) - torch.log_softmax(s, -1))).masked_fill(~valid, 0.0).sum(-1)
    kl = kl * temperature**2
    return kl if active is None else kl * active.to(kl.dtype)


class QueryProjection(nn.Module):
    """Maps student queries ``[B, K, d_s]`` to the teacher's width ``d_t`` for NTD."""

    def __init__(self, d_student: int, d_teacher: int):
        super().__init__()
        self.proj = nn.Linear(d_student, d_teacher)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.proj(q)


def distillation_terms(
    student_steps,
    teacher_steps,
    weighting: str = "adaptive",
    branches=("local", "global"),
    projection: nn.Module | None = None,
    obj_kl: bool = True,
):
    """Summed NTD and policy KL over the steps of a rollout, per episode ``[B]`` each.

    For goal-oriented tasks (``obj_kl``, an addition to the paper) the KL term also holds KL(teacher || student)
    over the object scores; without it the KL is the paper's, over the actions only.

    ``student_steps``/``teacher_steps``: per step ``(NavOutputs, active [B])`` pairs on the same states.
    """
    ntd = kl = None
    for (s_out, active), (t_out, _) in zip(student_steps, teacher_steps):
        step_ntd: torch.Tensor | float = 0.0
        for branch in branches:
            q_s, q_t = getattr(s_out, f"q_{branch}"), getattr(t_out, f"q_{branch}")
            if q_s is None or q_t is None:
                raise ConfigError(
                    f"NTD needs {branch} navigable queries from both teacher and student "
                    "(the dense variant and use_nqg=False have none)"
                )
            if projection is not None:
                q_s = projection(q_s)
            step_ntd = step_ntd + ntd_loss(q_t, q_s, weighting, active)
        valid = s_out.fused_mask & t_out.fused_mask
        step_kl = policy_kl(t_out.fused_logits, s_out.fused_logits, valid, active)
        if obj_kl and bool(s_out.obj_mask.any()):  # grounding: the same KL over the object scores
            step_kl = step_kl + policy_kl(t_out.obj_logits, s_out.obj_logits, s_out.obj_mask & t_out.obj_mask, active)
        ntd = step_ntd if ntd is None else ntd + step_ntd
        kl = step_kl if kl is None else kl + step_kl
    return ntd, kl


QUERY_PROJECTION_FILE = "query_projection.safetensors"


def load_query_projection(checkpoint_dir) -> QueryProjection | None:
    """The QueryProjection trained beside a distilled student (kept in its checkpoint's optimizer state, or on
    its own in ``query_projection.safetensors``, as the shipped demo weights have it), or None."""
    from pathlib import Path

    from safetensors.torch import load_file

    own = Path(checkpoint_dir) / QUERY_PROJECTION_FILE
    path = Path(checkpoint_dir) / "optimizer.safetensors"
    if own.exists():
        tensors = load_file(str(own))
    elif path.exists():
        tensors = {
            k[len("module.query_projection.") :]: v
            for k, v in load_file(str(path)).items()
            if k.startswith("module.query_projection.")
        }
    else:
        return None
    if not tensors:
        return None
    d_teacher, d_student = tensors["proj.weight"].shape
    projection = QueryProjection(d_student, d_teacher)
    projection.load_state_dict(tensors)
    return projection.eval()


def magic_terms(student_steps, teacher_steps, projection: nn.Module | None = None):
    """A MAGIC-style baseline: attention + feature + logit distillation, per episode ``[B]`` each.

    - attention: squared error between the head-averaged attention maps of the policy heads (branch
      tokens attending to the aligned state F*; same tokens and K slots in teacher and student);
    - feature: squared error between the slot-averaged aligned states F* (student projected);
    - logit: KL(pi_T || pi_S) over the valid actions, as the policy KL.
    """
    attn = feat = logit = None
    for (s_out, active), (t_out, _) in zip(student_steps, teacher_steps):
        if s_out.attentions is None or t_out.attentions is None or s_out.state is None or t_out.state is None:
            raise ConfigError("MAGIC-style distillation needs attention maps and aligned states (qad/shared models)")
        a = 0.0
        for name in ("head_local", "head_global"):
            p_s, p_t = s_out.attentions[name][-1].mean(1), t_out.attentions[name][-1].mean(1).detach()
            a = a + (p_s - p_t).pow(2).sum((-1, -2))
        s_state = projection(s_out.state) if projection is not None else s_out.state
        f = (s_state.mean(1) - t_out.state.detach().mean(1)).pow(2).mean(-1)
        k = policy_kl(t_out.fused_logits, s_out.fused_logits, s_out.fused_mask & t_out.fused_mask, active)
        mask = active.to(f.dtype)
        attn = a * mask if attn is None else attn + a * mask
        feat = f * mask if feat is None else feat + f * mask
        logit = k if logit is None else logit + k
    return attn, feat, logit
