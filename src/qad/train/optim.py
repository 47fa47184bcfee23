"""Optimisation: AdamW/SGD parameter groups, the warm-up + linear-decay schedule, and the weight average (EMA)."""

from __future__ import annotations

import contextlib

import torch

from ..errors import ConfigError
from .config import TrainConfig


class WeightAverage:
    """Exponential moving average of a model's floating-point weights (FP32 copies, keyed as its state dict).

    Update ``t`` (1-based) uses decay ``min(decay, (1 + t) / (10 + t))``, so early averages are not dominated by
    the initial weights."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ConfigError(f"ema_decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.shadow = {k: v.detach().float().clone() for k, v in model.state_dict().items() if v.is_floating_point()}
        live = model.state_dict(keep_vars=True)  # the model's own tensors: updated in place, also by load_state_dict
        self._live = [live[k] for k in self.shadow]

    def update(self, step: int) -> None:
        weight = 1.0 - min(self.decay, (1 + step) / (10 + step))
        with torch.no_grad():
            torch._foreach_lerp_(list(self.shadow.values()), [t.detach().float() for t in self._live], weight)

    @contextlib.contextmanager
    def applied(self, model: torch.nn.Module):
        """Inside the block the model holds the average; its own weights come back exactly afterwards."""
        own = {k: v.detach().clone() for k, v in model.state_dict().items() if k in self.shadow}
        model.load_state_dict(self.shadow, strict=False)
        try:
            yield
        finally:
            model.load_state_dict(own, strict=False)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig):
    groups: dict[tuple[bool, bool], list] = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            no_decay = p.ndim < 2 or "norm" in name.lower() or name.endswith(".bias")
            groups.setdefault((".text.bert." in f".{name}", no_decay), []).append(p)
    param_groups = [
        {
            "params": params,
            "weight_decay": 0.0 if no_decay else cfg.weight_decay,
            "lr": cfg.lr * (cfg.text_lr_mult if text else 1.0),
        }
        for (text, no_decay), params in sorted(groups.items())
    ]
    opt: torch.optim.Optimizer
    if cfg.optimizer == "adamw":
        # one fused kernel over all parameters: ~4x faster updates on CPU than the per-tensor loop
        opt = torch.optim.AdamW(param_groups, lr=cfg.lr, betas=(0.9, 0.98), fused=True)
    elif cfg.optimizer == "sgd":
        opt = torch.optim.SGD(param_groups, lr=cfg.lr, momentum=0.9)
    else:
        raise ConfigError(f"unknown optimizer {cfg.optimizer!r} (adamw or sgd)")

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, WarmupLinearDecay(cfg.warmup_iters, cfg.iters))


class WarmupLinearDecay:
    """Learning-rate factor: linear warm-up over ``warmup`` iterations, then linear decay to 0 at ``total``;
    ``fit(it, total)`` decays from the factor at ``it`` to 0 at a new ``total`` instead (each fit replaces the
    last from ``it`` on). A callable object, so the scheduler's state_dict keeps the fit."""

    def __init__(self, warmup: int, total: int):
        self.warmup, self.planned, self.total = warmup, total, total
        self.fit_at: int | None = None
        self.fit_factor: float | None = None

    @property
    def fitted(self) -> bool:
        return self.fit_at is not None

    def __call__(self, it: int) -> float:
        if self.fit_at is not None and self.fit_factor is not None and it >= self.fit_at:  # self.fitted (fit sets both)
            return max(0.0, self.fit_factor * (self.total - it) / max(1, self.total - self.fit_at))
        if it < self.warmup:
            return (it + 1) / max(1, self.warmup)
        return max(0.0, (self.planned - it) / max(1, self.planned - self.warmup))

    def fit(self, it: int, total: int) -> None:
        self.fit_at, self.fit_factor, self.total = it, self(it), total
