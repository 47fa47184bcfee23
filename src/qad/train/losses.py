"""The training losses that read rollout results: imitation (teacher forcing / DAgger labels), object
grounding, and the progress monitor's regression."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..agent.rollout import IGNORE, RolloutResult, StepRecord


def imitation_loss(result: RolloutResult, batch_size: int) -> torch.Tensor:
    """Cross-entropy of the fused scores against the expert labels, summed over steps, per episode."""
    total = None
    for step in result.steps:
        loss = F.cross_entropy(step.outputs.fused_logits.float(), step.labels, ignore_index=IGNORE, reduction="sum")
        total = loss if total is None else total + loss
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
    out = [float("nan") if d is None else 1.0 if d[s] == 0 else min(1.0, max(0.0, 1.0 - d[c] / d[s]))
           for d, s, c in zip(result.goal_dists, start, step.current)]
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
