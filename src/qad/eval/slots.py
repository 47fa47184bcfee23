"""How many directions the navigable query slots carry: mean pairwise cosine and effective rank of the K_L local
and K_G global slots, per decision step, over a model's own greedy rollouts.

A branch whose slots have a mean pairwise cosine near 1 and an effective rank near 1 has collapsed: its K slots
are one pooled query, and NTD's slot-wise weights have nothing to tell apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

BRANCHES = ("local", "global")


def slot_diversity(queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``queries [B,K,d]`` -> per agent ``[B]``: the mean cosine between different slots, and the effective rank
    (exp of the entropy of the normalised singular values; Roy & Vetterli 2007): K for K orthogonal slots of
    equal norm, 1 for K copies of one."""
    q = queries.detach().double()
    k = q.shape[1]
    unit = torch.nn.functional.normalize(q, dim=-1)
    sims = unit @ unit.transpose(1, 2)
    mean_cos = (sims.sum((1, 2)) - sims.diagonal(dim1=1, dim2=2).sum(-1)) / max(k * (k - 1), 1)
    sv = torch.linalg.svdvals(q)
    p = sv / sv.sum(-1, keepdim=True).clamp_min(1e-300)
    eff_rank = torch.exp(-(p * torch.log(p.clamp_min(1e-300))).sum(-1))
    return mean_cos, eff_rank


@dataclass
class SlotReport:
    """Per branch, per decision step (0, 1, ...): the mean over active agents of ``slot_diversity``'s two
    numbers, and the count of agents averaged (``agents``); ``overall`` averages every active agent-step."""

    episodes: int
    steps: dict = field(default_factory=dict)  # branch -> [{"step", "mean_cos", "eff_rank", "agents"}]
    overall: dict = field(default_factory=dict)  # branch -> {"mean_cos", "eff_rank", "k"}

    def to_dict(self) -> dict:
        return {"episodes": self.episodes, "steps": self.steps, "overall": self.overall}


def measure_slots(model, env, episodes, tokenizer, batch_size: int = 16, max_steps: int | None = None) -> SlotReport:
    """Roll ``model`` out greedily on ``episodes`` (in ``env``) and measure its query slots at every step.
    ``max_steps`` keeps only the first steps of each episode. A model without query slots (dense, no NQG)
    gives an empty report."""
    from ..agent.rollout import rollout

    sums: dict = {b: {} for b in BRANCHES}
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for start in range(0, len(episodes), batch_size):
            res = rollout(model, env, episodes[start : start + batch_size], tokenizer, mode="argmax")
            for t, step in enumerate(res.steps[:max_steps]):
                for branch in BRANCHES:
                    q = getattr(step.outputs, f"q_{branch}")
                    if q is None or not bool(step.active.any()):
                        continue
                    cos, rank = slot_diversity(q[step.active])
                    acc = sums[branch].setdefault(t, [0.0, 0.0, 0, q.shape[1]])
                    acc[0] += float(cos.sum())
                    acc[1] += float(rank.sum())
                    acc[2] += int(cos.numel())
    model.train(was_training)
    report = SlotReport(episodes=len(episodes))
    for branch, by_step in sums.items():
        if not by_step:
            continue
        report.steps[branch] = [
            {"step": t, "mean_cos": c / n, "eff_rank": r / n, "agents": n}
            for t, (c, r, n, _) in sorted(by_step.items())
        ]
        n_all = sum(v[2] for v in by_step.values())
        report.overall[branch] = {
            "mean_cos": sum(v[0] for v in by_step.values()) / n_all,
            "eff_rank": sum(v[1] for v in by_step.values()) / n_all,
            "k": next(iter(by_step.values()))[3],
        }
    return report


def slot_lines(name: str, report: SlotReport) -> list[str]:
    """One line per branch: ``name local: mean cosine 0.998, effective rank 1.6 of 32 (first steps: ...)``."""
    lines = []
    for branch, o in report.overall.items():
        first = ", ".join(f"{s['mean_cos']:.3f}" for s in report.steps[branch][:3])
        lines.append(
            f"{name} {branch}: mean pairwise cosine {o['mean_cos']:.3f}, effective rank {o['eff_rank']:.1f} of "
            f"{o['k']} (steps 0-2: {first})"
        )
    return lines or [f"{name}: no query slots"]
