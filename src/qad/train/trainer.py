"""The training loop shared by pretraining, fine-tuning and distillation.

A run directory holds ``train_config.json``, ``log.jsonl`` (one JSON object per logged iteration or
validation), ``tb/`` (TensorBoard), ``last/`` (the resumable checkpoint), ``best/`` (the best by the task's
selection metric on val_unseen) and ``preds/<split>_iter<N>.json`` (predictions of every validation).
With ``ema_decay`` set, validation (and so ``best/``) uses the moving average of the weights; ``last/`` holds
the trained weights and, while resumable, the average beside them.

A step whose loss or gradient norm is not finite (or whose sampled rollout meets NaN/+inf logits) is skipped:
no optimizer, scheduler or average update, while the iteration and the sampler advance; it is counted
(``nonfinite_steps`` in the log and the checkpoint); a validation or checkpoint due right after one is left out.
``max_nonfinite_steps`` in a row, or a run that ends on one, stop with ``RunFault`` and leave ``best/`` and
``last/`` as they were. On resume ``log.jsonl`` (and TensorBoard, ``purge_step``) drop the records past the
checkpoint's iteration.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..data.annotations import Episode, load_episodes
from ..data.graph import GraphStore
from ..env.env import NavEnv
from ..env.expert import ExpertPolicy
from ..errors import ConfigError, DataError, RunFault
from .checkpoint import load_checkpoint, recover_checkpoints, save_checkpoint
from .config import TrainConfig, check_val_subset
from .distributed import average_gradients, barrier, gather_lists, init_from_env, shard
from ..agent.rollout import encode_instructions, rollout
from .losses import ProgressMonitor, grounding_loss, imitation_loss, progress_loss
from .tasks import get_task


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class EpisodeSampler:
    """Deterministic epochs of shuffled batches; its position is part of the checkpoint."""

    def __init__(self, n: int, batch_size: int, seed: int):
        if n == 0:
            raise ConfigError("no training episodes")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.epoch, self.pos = 0, 0
        self._perm = self._permutation()

    def _permutation(self) -> np.ndarray:
        return np.random.default_rng([self.seed, self.epoch]).permutation(self.n)

    def next(self) -> list[int]:
        out = []
        while len(out) < self.batch_size:
            if self.pos >= self.n:
                self.epoch, self.pos = self.epoch + 1, 0
                self._perm = self._permutation()
            take = min(self.batch_size - len(out), self.n - self.pos)
            out.extend(self._perm[self.pos: self.pos + take].tolist())
            self.pos += take
        return out

    def state(self) -> dict:
        return {"epoch": self.epoch, "pos": self.pos}

    def load(self, state: dict) -> None:
        self.epoch, self.pos = state["epoch"], state["pos"]
        self._perm = self._permutation()


def cpu_has_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX), where CPU autocast pays off."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(flag in flags for flag in (" avx512_bf16", " amx_bf16"))


class WeightAverage:
    """Exponential moving average of a model's floating-point weights (FP32 copies, keyed as its state dict).

    Update ``t`` (1-based) uses decay ``min(decay, (1 + t) / (10 + t))``, so early averages are not dominated by
    the initial weights."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ConfigError(f"ema_decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.shadow = {k: v.detach().float().clone() for k, v in model.state_dict().items() if v.is_floating_point()}
        live = model.state_dict(keep_vars=True)   # the model's own tensors: updated in place, also by load_state_dict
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
    groups = [{"params": params, "weight_decay": 0.0 if no_decay else cfg.weight_decay,
               "lr": cfg.lr * (cfg.text_lr_mult if text else 1.0)}
              for (text, no_decay), params in sorted(groups.items())]
    if cfg.optimizer == "adamw":
        # one fused kernel over all parameters: ~4x faster updates on CPU than the per-tensor loop
        opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.98), fused=True)
    elif cfg.optimizer == "sgd":
        opt = torch.optim.SGD(groups, lr=cfg.lr, momentum=0.9)
    else:
        raise ConfigError(f"unknown optimizer {cfg.optimizer!r} (adamw or sgd)")

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, WarmupLinearDecay(cfg.warmup_iters, cfg.iters))


class WarmupLinearDecay:
    """Learning-rate factor: linear warm-up over ``warmup`` iterations, then linear decay to 0 at ``total``;
    ``fit(it, total)`` decays from the factor at ``it`` to 0 at a new ``total`` instead (each fit replaces the
    last from ``it`` on). A callable object, so the scheduler's state_dict keeps the fit."""

    def __init__(self, warmup: int, total: int):
        self.warmup, self.planned, self.total = warmup, total, total
        self.fit_at, self.fit_factor = None, None

    @property
    def fitted(self) -> bool:
        return self.fit_at is not None

    def __call__(self, it: int) -> float:
        if self.fitted and it >= self.fit_at:
            return max(0.0, self.fit_factor * (self.total - it) / max(1, self.total - self.fit_at))
        if it < self.warmup:
            return (it + 1) / max(1, self.warmup)
        return max(0.0, (self.planned - it) / max(1, self.planned - self.warmup))

    def fit(self, it: int, total: int) -> None:
        self.fit_at, self.fit_factor, self.total = it, self(it), total


@dataclass
class Data:
    """Everything a run reads: graphs, features, tokenizer, episodes per split."""

    root: Path
    graphs: GraphStore
    features: object
    tokenizer: object
    splits: dict[str, list[Episode]]
    objects: object = None


def is_split_file(name) -> bool:
    """Whether a ``splits`` entry names an annotation file (a path) rather than a split of the dataset."""
    text = str(name)
    return isinstance(name, Path) or "/" in text or "\\" in text or text.endswith((".json", ".jsonl"))


def _episodes_of_file(path: Path, root: Path, dataset: str, graphs: GraphStore) -> list[Episode]:
    """Episodes of an annotation file of any name in ``dataset``'s release format (e.g. augmentation data)."""
    from ..data import annotations
    from ..errors import DataError

    if hasattr(annotations, "load_episode_file"):
        return annotations.load_episode_file(path, dataset, root, graphs)
    if dataset in ("rxr", "soon"):
        parse = annotations.parse_rxr if dataset == "rxr" else annotations.parse_soon
        episodes = parse(annotations.read_jsonl(path), path)
    else:
        from ..paths import read_json

        records = read_json(path)
        if not isinstance(records, list):
            raise DataError(path, "expected a list of records")
        if dataset == "reverie":
            from ..data.objects import BBoxIndex

            episodes = annotations.parse_reverie(records, path, BBoxIndex(root).object_viewpoints)
        else:
            episodes = annotations.parse_r2r(records, path, dataset)
    return annotations.validate_episodes(episodes, graphs, path)[0]


def load_data(root, dataset: str, splits, blind: bool = False, tokenizer_path=None,
              view_features: str | Path | None = None, object_features: str | Path | None = None,
              img_feat_dim: int | None = None, obj_feat_dim: int | None = None, progress: bool = True) -> Data:
    """Graphs, features, tokenizer and the episodes of ``splits`` (split names of the dataset, or paths of
    annotation files in its release format, keyed as given). Features: ``view_features``/``object_features``
    where given, else the root's (``qad.data.feature_builder.resolve_features``); ``img_feat_dim`` /
    ``obj_feat_dim`` (the model's widths; None: the file's) keep a wider file's first columns and refuse
    a narrower one. Goal-oriented datasets need object features."""
    from ..data.feature_builder import resolve_features
    from ..data.features import FeatureStore, ObjectFeatureStore
    from ..data.text import load_tokenizer
    from ..errors import DataError

    root = Path(root)
    graphs = GraphStore(root)
    paths = resolve_features(root, view_features, object_features, progress=progress)
    features = FeatureStore(paths.views, dim=img_feat_dim)
    tokenizer = load_tokenizer(tokenizer_path)
    loaded = {}
    for split in dict.fromkeys(splits):
        if is_split_file(split):
            eps = _episodes_of_file(Path(split), root, dataset, graphs)
        else:
            eps = load_episodes(root, dataset, split, graphs)
        if blind:
            for ep in eps:
                ep.instruction, ep.token_ids = "", None
        for scan in {e.scan for e in eps}:
            features.check_covers(scan, graphs[scan].viewpoints)
        loaded[str(split)] = eps
    objects = None
    if get_task(dataset).grounding:
        if paths.objects is None or not Path(paths.objects).exists():
            raise DataError(root, f"{dataset} needs object features: pass --object-features FILE, or put "
                            "features/objects.h5 or object boxes (REVERIE/BBox/ or REVERIE/BBoxes.json) in the root")
        objects = ObjectFeatureStore(paths.objects, dim=obj_feat_dim)
    return Data(root, graphs, features, tokenizer, loaded, objects)


def validation_episodes(episodes: list, n: int | None, how: str = "spread") -> list:
    """``n`` of a split's episodes: its first ``n`` ("prefix"), or ``n`` evenly spaced over the whole split
    ("spread": every house of a split whose episodes are grouped by house)."""
    check_val_subset(how)
    if not n or n >= len(episodes):
        return list(episodes)
    if how == "prefix":
        return list(episodes[:n])
    return [episodes[i * len(episodes) // n] for i in range(n)]


def evaluate_split(model, data: Data, split: str, batch_size: int = 16, max_steps: int = 15,
                   max_episodes: int | None = None, rank: int = 0, world: int = 1, subset: str = "spread"):
    """Greedy rollouts on a split (or ``max_episodes`` of it, see ``validation_episodes``); returns
    (summary, per_episode, predictions) gathered over ranks."""
    from ..eval.metrics import score_episode, summarize

    episodes = validation_episodes(data.splits[split], max_episodes, subset)
    mine = shard(episodes, rank, world)
    was_training = model.training
    model.eval()
    env = NavEnv(data.graphs, data.features, max_steps=max_steps, objects=data.objects)
    preds, scores = [], []
    with torch.no_grad():
        for start in range(0, len(mine), batch_size):
            batch = mine[start: start + batch_size]
            res = rollout(model, env, batch, data.tokenizer, mode="argmax")
            for ep, traj in zip(batch, res.trajectories):
                preds.append(traj)
                if ep.has_goal:
                    direction = (traj["obj_heading"], traj["obj_elevation"]) if "obj_heading" in traj else None
                    s = score_episode(data.graphs[ep.scan], ep, [t[0] for t in traj["trajectory"]],
                                      pred_objid=traj.get("pred_objid"), obj_direction=direction)
                    scores.append(dict(s, instr_id=ep.instr_id))
    model.train(was_training)
    preds, scores = gather_lists(preds), gather_lists(scores)
    summary = summarize(scores) if scores else {}
    return summary, scores, preds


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


def finetune_rollouts(trainer: "Trainer", batch: list[Episode], it: int, txt_embeds, followers=(),
                      attentions: bool = False):
    """Yield (mode, weight, RolloutResult) for each rollout of one fine-tuning iteration."""
    for mode, weight in finetune_modes(trainer.cfg, it):
        sample = mode == "sample"
        yield mode, weight, rollout(_FiniteLogits(trainer.model) if sample else trainer.model, trainer.env, batch, trainer.data.tokenizer, mode=mode,
                                    followers=followers, generator=trainer.gen if sample else None,
                                    txt_embeds=txt_embeds, attentions=attentions,
                                    temperature=trainer.cfg.sample_temperature,
                                    expert_prob=trainer.cfg.dagger_expert_prob if sample else 0.0,
                                    expert=ExpertPolicy(trainer.task.expert if sample else "path"))


def own_loss(trainer: "Trainer", res, local_batch: int, mode: str, logs: dict) -> torch.Tensor:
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


StepFn = Callable[[list[Episode], int], tuple[torch.Tensor, dict]]


class Trainer:
    """Runs ``cfg.iters`` iterations of ``step_fn`` (fewer with ``fit_schedule``) with validation, logging and
    exact resume."""

    def __init__(self, model, cfg: TrainConfig, data: Data, out_dir, device: str = "cpu",
                 step_fn: StepFn | None = None, resume: bool = False, progress: bool = True,
                 extra_modules: dict[str, torch.nn.Module] | None = None):
        if cfg.amp_cpu == "auto":   # decided once, here, and saved with the run so that a resume computes alike
            cfg = dataclasses.replace(cfg, amp_cpu=device == "cpu" and cpu_has_bf16())
        self.model, self.cfg, self.data, self.device = model, cfg, data, device
        self.extra_modules = torch.nn.ModuleDict(extra_modules or {})
        if cfg.progress_weight and "progress" not in self.extra_modules:
            if model.config.interaction == "dense":
                raise ConfigError("progress_weight: the progress monitor reads the aligned state, which the dense "
                                  "variant has not")
            self.extra_modules["progress"] = ProgressMonitor(model.config.hidden_size).to(device)
        self.out = Path(out_dir)
        self.rank, self.world = init_from_env(device)
        self.task = get_task(cfg.dataset)
        self.step_fn = step_fn or self.finetune_step
        self.progress = progress
        self.env = NavEnv(data.graphs, data.features, max_steps=cfg.max_steps, objects=data.objects)
        self.train_eps = [ep for split in cfg.train_splits for ep in data.splits[split]]
        if cfg.batch_size > len(self.train_eps) >= self.world:   # larger batches only repeat episodes
            capped = len(self.train_eps) - len(self.train_eps) % self.world
            if self.rank == 0:
                print(f"qad: note: batch size {cfg.batch_size} capped at {capped}, the number of training "
                      "episodes", file=sys.stderr, flush=True)
            cfg = self.cfg = dataclasses.replace(cfg, batch_size=capped)
        if cfg.batch_size % self.world:
            raise ConfigError(f"batch size {cfg.batch_size} does not split over {self.world} processes")
        self.sampler = EpisodeSampler(len(self.train_eps), cfg.batch_size, cfg.seed)
        self.trained = torch.nn.ModuleList([model, self.extra_modules])
        self.optimizer, self.scheduler = make_optimizer(self.trained, cfg)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.iter, self.best = 0, None
        self.nonfinite, self.nonfinite_run = 0, 0       # skipped steps: in all, and in a row now
        self.ema = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay else None
        self._tb, self._purge_step = None, None
        if self.rank == 0:
            for note in recover_checkpoints(self.out):
                print(f"qad: note: {note}", file=sys.stderr, flush=True)
        barrier()
        if resume:
            self._resume()
        elif self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            cfg.save(self.out / "train_config.json")

    # ----------------------------------------------------------------- steps
    def finetune_step(self, batch: list[Episode], it: int) -> tuple[torch.Tensor, dict]:
        """Imitation (teacher forcing x ml_weight) plus, for DAgger, a sampled rollout supervised by the expert."""
        loss, logs = 0.0, {}
        txt = self.model.encode_text(*encode_instructions(batch, self.data.tokenizer, self.device))
        for mode, weight, res in finetune_rollouts(self, batch, it, txt):
            loss = loss + weight * own_loss(self, res, len(batch), mode, logs)
        return loss, logs

    # ----------------------------------------------------------------- loop
    def train(self) -> dict:
        """The loop; TensorBoard is flushed and closed however it ends (an interrupt, a fault)."""
        try:
            return self._train()
        finally:
            if self._tb is not None:
                self._tb.close()
                self._tb = None

    def _train(self) -> dict:
        cfg = self.cfg
        bar = None
        if self.progress and self.rank == 0:
            from tqdm import tqdm

            bar = tqdm(total=self.total_iters, initial=self.iter, desc=f"train {self.out.name}", unit="it",
                       dynamic_ncols=True)
        t0, start_iter = time.time(), self.iter
        fit_mark = (t0, start_iter)                    # the pace window of --fit-schedule
        while self.iter < self.total_iters:
            if cfg.time_budget_s is not None and time.time() - t0 > cfg.time_budget_s:
                self.log({"iter": self.iter, "stopped": "time budget", "elapsed": round(time.time() - t0, 2)})
                if self.nonfinite_run:
                    self._diverged(f"the time budget ran out after {self.nonfinite_run} non-finite step(s)")
                self.validate()
                self.save("last")
                break
            self.model.train()
            idx = self.sampler.next()
            batch = shard([self.train_eps[i] for i in idx], self.rank, self.world)
            skipped = self._step(batch)
            logs = skipped if isinstance(skipped, dict) else {}
            if isinstance(skipped, str):
                self.nonfinite, self.nonfinite_run = self.nonfinite + 1, self.nonfinite_run + 1
                logs = {"loss": None, "skipped": skipped}
            else:
                self.nonfinite_run = 0
            self.iter += 1
            logs = dict(logs, lr=self.scheduler.get_last_lr()[0])
            if self.nonfinite:
                logs["nonfinite_steps"] = self.nonfinite
            if self.nonfinite_run:
                self.log(dict(logs, iter=self.iter, elapsed=round(time.time() - t0, 2)))
                if self.nonfinite_run >= max(1, cfg.max_nonfinite_steps):
                    self._diverged(f"{self.nonfinite_run} non-finite steps in a row (max_nonfinite_steps "
                                   f"{cfg.max_nonfinite_steps}; last: {skipped})")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss="skipped" if logs["loss"] is None else f"{logs['loss']:.3f}")
            if (self.iter % cfg.log_every == 0 or self.iter == self.total_iters) and not self.nonfinite_run:
                self.log(dict(logs, iter=self.iter, elapsed=round(time.time() - t0, 2)))
            due = (cfg.val_every and (self.iter % cfg.val_every == 0 or self.iter == self.total_iters)) \
                or (cfg.checkpoint_every and self.iter % cfg.checkpoint_every == 0) or self.iter == self.total_iters
            if due and self.nonfinite_run:     # weights that just gave a NaN: neither validated nor saved
                if self.iter >= self.total_iters:
                    self._diverged(f"its last {self.nonfinite_run} step(s) were non-finite")
                self.log({"iter": self.iter, "not_validated_or_saved": "the step before was non-finite"})
                continue
            validated = False
            if cfg.val_every and (self.iter % cfg.val_every == 0 or self.iter == self.total_iters):
                self.validate()
                validated = True
            if cfg.fit_schedule and self.iter < self.total_iters \
                    and (validated if cfg.val_every else (self.iter - start_iter) % 20 == 0):
                now = time.time()
                self._fit_schedule(now - t0, now - fit_mark[0], self.iter - fit_mark[1], bar)
                fit_mark = (now, self.iter)
            if validated or (cfg.checkpoint_every and self.iter % cfg.checkpoint_every == 0) \
                    or self.iter == self.total_iters:
                self.save("last", resumable=self.iter < self.total_iters)
        if bar is not None:
            bar.close()
        return {"iter": self.iter, "best": self.best}

    def _step(self, batch: list[Episode]) -> dict | str:
        """One optimizer step on ``batch``: the step function's logs, or why the step was skipped (a string)."""
        cfg = self.cfg
        self.optimizer.zero_grad(set_to_none=True)
        try:
            with self._autocast():
                loss, logs = self.step_fn(batch, self.iter)
        except NonFiniteStep as exc:
            self._all_finite(math.nan)              # the other processes learn it at their loss check
            return str(exc)
        value = float(loss.detach()) if torch.is_tensor(loss) else float(loss)
        if not self._all_finite(value):
            return "non-finite loss"
        if torch.is_tensor(loss) and loss.requires_grad:
            loss.backward()
        average_gradients(self.trained)
        params = [p for p in self.trained.parameters() if p.grad is not None]
        if params:
            norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip if cfg.grad_clip else math.inf))
            if not self._all_finite(norm):
                self.optimizer.zero_grad(set_to_none=True)
                return "non-finite gradient norm"
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.iter + 1)
        return dict(logs, loss=value)

    def _all_finite(self, value: float) -> bool:
        """Whether ``value`` is finite on every process (all of them skip a step together)."""
        ok = math.isfinite(value)
        if self.world > 1:
            import torch.distributed as dist

            flag = torch.tensor([0.0 if ok else 1.0], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            ok = float(flag) == 0.0
        return ok

    def _diverged(self, why: str) -> None:
        kept = [name for name in ("best", "last") if (self.out / name).exists()]
        raise RunFault(f"{self.out}: training diverged at iteration {self.iter}: {why}; "
                       + (f"{' and '.join(n + '/' for n in kept)} kept as they were" if kept else "no checkpoint written"))

    @property
    def total_iters(self) -> int:
        """Where the learning rate reaches 0 and training ends: ``cfg.iters``, or fewer once the schedule is fitted."""
        return self.scheduler.lr_lambdas[0].total

    def _fit_schedule(self, elapsed: float, window_s: float, window_iters: int, bar=None) -> None:
        """Refit the schedule to the iterations the time budget buys at the pace of the last ``window_iters``
        ones (``window_s`` seconds, validation included), so that the learning rate decays to 0 as the time
        runs out; called at every validation, so a run whose iterations slow down still ends at 0. Never past
        ``cfg.iters``; the factor is continuous at every refit."""
        schedule = self.scheduler.lr_lambdas[0]
        if self.cfg.time_budget_s is None or window_iters <= 0 or window_s <= 0 or self.iter < schedule.warmup:
            return
        affordable = self.iter + int((self.cfg.time_budget_s - elapsed) * window_iters / window_s)
        schedule.fit(self.iter, max(self.iter + 1, min(schedule.planned, affordable)))   # one object, every group
        self.log({"iter": self.iter, "fitted_schedule_iters": schedule.total, "elapsed": round(elapsed, 2)})
        if bar is not None:
            bar.total = schedule.total
            bar.refresh()

    def _autocast(self):
        if self.cfg.amp and self.device.startswith("cuda"):
            return torch.autocast("cuda", dtype=torch.bfloat16)
        if self.cfg.amp_cpu and self.device == "cpu":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def validate(self) -> dict:
        if self.ema is None:
            return self._validate()
        with self.ema.applied(self.model):
            return self._validate()

    def _validate(self) -> dict:
        cfg = self.cfg
        results = {}
        for split in cfg.val_splits:
            if split not in self.data.splits:
                continue
            summary, _, preds = evaluate_split(self.model, self.data, split, max_steps=cfg.max_steps,
                                               max_episodes=cfg.val_max_episodes, rank=self.rank, world=self.world,
                                               subset=cfg.val_subset)
            results[split] = summary
            if self.rank == 0:
                from ..paths import atomic_write_text

                atomic_write_text(self.out / "preds" / f"{split}_iter{self.iter}.json", json.dumps(preds))
        self.log({"iter": self.iter, **{f"{s}/{k}": v for s, m in results.items() for k, v in m.items()}})
        sel = results.get("val_unseen") or next(iter(results.values()), None)
        if sel:
            score = [float(sel.get(k, 0.0)) for k in self.task.select_keys]
            if self.best is None or score > self.best["score"]:
                self.best = {"iter": self.iter, "score": score, "metrics": sel}
                self.save("best", resumable=False)
        return results

    # ----------------------------------------------------------------- state
    def log(self, record: dict) -> None:
        if self.rank != 0:
            return
        with open(self.out / "log.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")
        try:
            if self._tb is None:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.out / "tb"), purge_step=self._purge_step)
            for k, v in record.items():
                if k != "iter" and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(k, v, record["iter"])
        except ImportError:
            pass

    def save(self, name: str, resumable: bool = True) -> None:
        """Write ``out/name``; a checkpoint that is not ``resumable`` (best/, a finished last/) leaves the
        optimizer's moments out, and shares best/'s model file when it holds the same weights."""
        barrier()
        if self.rank == 0:
            state = {"iter": self.iter, "sampler": self.sampler.state(), "scheduler": self.scheduler.state_dict(),
                     "best": self.best, "train_config": self.cfg.to_dict(), "nonfinite_steps": self.nonfinite}
            extra = {"generator.sample": self.gen.get_state()}
            extra.update({f"module.{k}": v.detach().cpu().clone() for k, v in self.extra_modules.state_dict().items()})
            if self.ema is not None and resumable:
                extra.update({f"ema.{k}": v for k, v in self.ema.shadow.items()})
            same = self.out / "best" if name != "best" and self.best and self.best["iter"] == self.iter \
                and self.ema is None else None
            save_checkpoint(self.out / name, self.model, self.optimizer if resumable else None, state, extra,
                            same_weights_as=same)
        barrier()

    def _resume(self) -> None:
        last = self.out / "last"
        state, extra = load_checkpoint(last, self.optimizer)  # the model itself was built from last/
        try:
            self.iter = int(state["iter"])
            self.sampler.load(state["sampler"])
            self.scheduler.load_state_dict(state["scheduler"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(last / "trainer_state.json", f"bad trainer state: {exc!r}") from None
        self.best = state.get("best")
        self.nonfinite = int(state.get("nonfinite_steps", 0))
        if self.rank == 0:
            self._trim_log()
        self._purge_step = self.iter + 1            # TensorBoard drops the steps >= this
        if "generator.sample" in extra:
            self.gen.set_state(extra["generator.sample"])
        if self.ema is not None:
            missing = [k for k in self.ema.shadow if f"ema.{k}" not in extra]
            if missing:
                raise ConfigError(f"{last}: no weight average to resume (ema_decay {self.cfg.ema_decay} needs it)")
            self.ema.shadow = {k: extra[f"ema.{k}"].float().clone() for k in self.ema.shadow}
        modules = {k[len("module."):]: v for k, v in extra.items() if k.startswith("module.")}
        if modules or len(self.extra_modules):
            self.extra_modules.load_state_dict(modules, strict=True)

    def _trim_log(self) -> None:
        """Drop the log records past the checkpoint's iteration (and a line cut short by a kill), atomically."""
        from ..paths import atomic_write_text

        path = self.out / "log.jsonl"
        if not path.exists():
            return
        kept, dropped = [], 0
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                record = json.loads(line)
                late = isinstance(record, dict) and isinstance(record.get("iter"), (int, float)) \
                    and record["iter"] > self.iter
            except ValueError:
                late = True
            if late:
                dropped += 1
            else:
                kept.append(line)
        if dropped:
            atomic_write_text(path, "".join(k + "\n" for k in kept))
