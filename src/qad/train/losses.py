"""Fine-tuning: its rollouts (``finetune_modes``, ``finetune_rollouts``) and the losses that read rollout results:
imitation (teacher forcing / DAgger labels), object grounding, the progress monitor's regression (``own_loss``
sums them as the trainer's fine-tuning step does)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..agent.rollout import IGNORE, RolloutResult, StepRecord, rollout
from ..data.annotations import Episode
from ..env.expert import ExpertPolicy
from .config import TrainConfig


def imitation_loss(result: RolloutResult, batch_size: int) -> torch.Tensor:
    """Cross-entropy of the fused scores against the expert labels, summed over steps, per episode."""
    total = None
    for step in result.steps:
        loss = F.cross_entropy(step.outputs.fused_logits.float(), step.labels, ignore_index=IGNORE, reduction="sum")
        total = loss if total is None else total + loss
    assert total is not None  # a rollout has at least one step
    return total / batch_size


class ProgressMonitor(torch.nn.Module):
    """The progress monitor of Ma et al. (2019): the step's state ``[B,K,d]`` (mean over its K slots)
    -> predicted progress to the goal ``[B]`` in (0, 1). A training-only auxiliary head: it shapes the
    state to track how much of the route (and so of the instruction) is done."""

    def __init__(self, d_model: int):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(d_model, d_model), torch.nn.GELU(), torch.nn.Linear(d_model, 1))

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(state.float().mean(1)).squeeze(-1))


def progress_labels(result: RolloutResult, step: StepRecord) -> torch.Tensor:
    """``[B]`` progress of each agent at ``step``: ``1 - d(here, goal) / d(start, goal)`` clipped to [0, 1]
    (1 at a start that is a goal); NaN for an agent without a goal."""
    start = result.steps[0].current
    out = [
        float("nan") if d is None else 1.0 if d[s] == 0 else min(1.0, max(0.0, 1.0 - d[c] / d[s]))
        for d, s, c in zip(result.goal_dists, start, step.current)
    ]
    return torch.tensor(out, device=step.active.device)


def progress_loss(result: RolloutResult, monitor: ProgressMonitor, batch_size: int) -> torch.Tensor:
    """Squared error of the monitor's progress at every step of the active agents with a goal, summed
    over steps, per episode."""
    total = torch.zeros(())
    for step in result.steps:
        labels = progress_labels(result, step)
        valid = step.active & ~torch.isnan(labels)
        if valid.any():
            pred = monitor(step.outputs.state)
            total = total + ((pred - labels.nan_to_num()) ** 2 * valid).sum()
    return total / batch_size


def grounding_loss(result: RolloutResult, batch_size: int) -> torch.Tensor:
    """Cross-entropy of the object scores at goal viewpoints (REVERIE/SOON), summed over steps."""
    total = None
    for step in result.steps:
        if step.obj_labels is None:
            continue
        loss = F.cross_entropy(step.outputs.obj_logits.float(), step.obj_labels, ignore_index=IGNORE, reduction="sum")
        total = loss if total is None else total + loss
    return total / batch_size if total is not None else torch.zeros(())


def finetune_modes(cfg: TrainConfig, it: int) -> list[tuple[str, float]]:
    """The rollouts of fine-tuning iteration ``it`` as (mode, loss weight): teacher forcing alone for
    imitation (and the first ``imitation_iters`` of DAgger), else teacher forcing x ml_weight + sampling."""
    if cfg.train_alg == "imitation" or it < cfg.imitation_iters:
        return [("teacher", 1.0)]
    return [("teacher", cfg.ml_weight)] * (cfg.ml_weight > 0) + [("sample", 1.0)]


class NonFiniteStep(Exception):
    """Raised inside a step whose numbers are no longer finite (e.g. NaN logits to sample from); the trainer
    skips that step."""


class _FiniteLogits:
    """The model, except that ``navigate`` raises NonFiniteStep when its fused logits hold NaN or +inf (what
    a sampled rollout would otherwise hand to ``torch.multinomial``)."""

    def __init__(self, model):
        self._model = model

    def __getattr__(self, name):
        return getattr(self._model, name)

    def navigate(self, *args, **kwargs):
        out = self._model.navigate(*args, **kwargs)
        logits = out.fused_logits.detach()
        if bool((logits.isnan() | logits.isposinf()).any()):
            raise NonFiniteStep("non-finite logits")
        return out


def finetune_rollouts(trainer, batch: list[Episode], it: int, txt_embeds, followers=(), attentions: bool = False):
    """Yield (mode, weight, RolloutResult) for each rollout of one fine-tuning iteration. ``followers``: the models
    run beside the driver, or a function of the rollout's mode giving them (none where a teacher cache answers)."""
    for mode, weight in finetune_modes(trainer.cfg, it):
        sample = mode == "sample"
        yield (
            mode,
            weight,
            rollout(
                _FiniteLogits(trainer.model) if sample else trainer.model,
                trainer.env,
                batch,
                trainer.data.tokenizer,
                mode=mode,
                followers=followers(mode) if callable(followers) else followers,
                generator=trainer.gen if sample else None,
                txt_embeds=txt_embeds,
                attentions=attentions,
                temperature=trainer.cfg.sample_temperature,
                expert_prob=trainer.cfg.dagger_expert_prob if sample else 0.0,
                expert=ExpertPolicy(trainer.task.expert if sample else "path"),
            ),
        )


def own_loss(trainer, res, local_batch: int, mode: str, logs: dict) -> torch.Tensor:
    """The model's own imitation + grounding (+ progress monitor) loss of one rollout, per episode of the
    global batch; ``logs`` gets ``loss_<mode>`` (imitation + grounding) and ``progress_<mode>`` (the monitor's
    unweighted error)."""
    cfg, world = trainer.cfg, trainer.world
    n = local_batch * world
    loss = imitation_loss(res, n) + cfg.og_weight * grounding_loss(res, n)
    logs[f"loss_{mode}"] = float(loss.detach()) * world
    if cfg.progress_weight:
        progress = progress_loss(res, trainer.extra_modules["progress"], n)
        logs[f"progress_{mode}"] = float(progress.detach()) * world
        loss = loss + cfg.progress_weight * progress
    return loss * world
