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

A run that ends (its iterations done, its time budget spent, or its plateau reached) says so in ``last/``'s
``trainer_state.json``, written with that checkpoint: ``"finished": true`` and ``"finished_by"`` (``FINISHED_BY``);
nothing resumes from it (``runs.stage_done``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..agent.envs import env_for
from ..agent.rollout import encode_instructions
from ..data.annotations import Episode
from ..distributed import average_gradients, barrier, init_from_env, shard
from ..errors import ConfigError, DataError, RunFault
from ..eval.rollouts import evaluate_split
from .checkpoint import STATE_KEYS, load_checkpoint, recover_checkpoints, save_checkpoint
from .config import TrainConfig
from .data import Data
from .losses import NonFiniteStep, ProgressMonitor, finetune_rollouts, own_loss
from .memory import check_batch_memory, random_states_kept
from .optim import WeightAverage, make_optimizer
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
        out: list[int] = []
        while len(out) < self.batch_size:
            if self.pos >= self.n:
                self.epoch, self.pos = self.epoch + 1, 0
                self._perm = self._permutation()
            take = min(self.batch_size - len(out), self.n - self.pos)
            out.extend(self._perm[self.pos : self.pos + take].tolist())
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


StepFn = Callable[[list[Episode], int], tuple[torch.Tensor, dict]]

AMP_PROBE_EPISODES = 4  # the batch of the precision probe (the first training episodes)
AMP_PROBE_REPEATS = 3  # timed steps of each precision, after one warm-up of each
AMP_PROBE_MARGIN = 0.05  # bfloat16 must be at least this much faster (or by the probe's spread, if larger)


def probe_cpu_autocast(trainer: "Trainer", clock: Callable[[], float] = time.perf_counter) -> dict:
    """Whether bfloat16 autocast pays off for this model on this CPU: its training step (forward and backward, no
    update) on the first ``AMP_PROBE_EPISODES`` training episodes (at most a batch), timed in FP32 and under
    autocast, alternating, ``AMP_PROBE_REPEATS`` times each after a warm-up of each. bfloat16 is chosen when its
    median step beats FP32's by more than ``AMP_PROBE_MARGIN`` and the spread of either ((max - min) / median), so
    it is never chosen when it is slower by more than the probe's noise. The weights, gradients and every random
    state are left as found. Returns ``{"fp32_s", "bf16_s", "spread", "episodes", "repeats", "bf16"}`` (seconds a
    step, medians)."""
    episodes = trainer.train_eps[: min(AMP_PROBE_EPISODES, trainer.cfg.batch_size)]
    was_training = trainer.model.training
    trainer.model.train()
    seconds: dict[bool, list[float]] = {False: [], True: []}
    with random_states_kept(trainer.gen):
        for repeat in range(AMP_PROBE_REPEATS + 1):
            for bf16 in (False, True) if repeat % 2 == 0 else (True, False):
                autocast = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
                start = clock()
                with autocast:
                    loss, _ = trainer.step_fn(episodes, 0)
                if torch.is_tensor(loss) and loss.requires_grad:
                    loss.backward()
                if repeat:
                    seconds[bf16].append(clock() - start)
                trainer.optimizer.zero_grad(set_to_none=True)
    trainer.model.train(was_training)
    fp32_s, bf16_s = (float(np.median(seconds[k])) for k in (False, True))
    spread = max((max(v) - min(v)) / max(float(np.median(v)), 1e-12) for v in seconds.values())
    chosen = bf16_s < fp32_s * (1 - max(AMP_PROBE_MARGIN, spread))
    return {
        "fp32_s": round(fp32_s, 4),
        "bf16_s": round(bf16_s, 4),
        "spread": round(spread, 4),
        "episodes": len(episodes),
        "repeats": AMP_PROBE_REPEATS,
        "bf16": bool(chosen),
    }


# The order of the model's parameters, which the optimizer's moments follow: 2 since the navigator's parts are
# modules (qad.models.parts); a checkpoint of layout 1 (no "param_layout") holds moments in the old order.
PARAM_LAYOUT = 2

# Why a run ended: its iterations done, its time budget spent, its plateau reached (TrainConfig.patience).
FINISHED_BY = ("iters", "time_budget", "plateau")


def check_param_layout(last: Path) -> None:
    """ConfigError when ``last``'s optimizer moments were saved in another parameter order than this model's."""
    from ..paths import read_json

    state_file = last / "trainer_state.json"
    try:
        state = read_json(state_file)
    except DataError:
        return  # a missing or unreadable state: load_checkpoint names it
    if not isinstance(state, dict) or any(k not in state for k in STATE_KEYS):
        return  # not a whole trainer state: load_checkpoint names it
    layout = state.get("param_layout", 1)
    if layout != PARAM_LAYOUT:
        raise ConfigError(
            f"{last}: written by an older qad (parameter layout {layout}, this one {PARAM_LAYOUT}): its weights "
            "load (predict, evaluate, --init), but its optimizer state cannot be resumed; continue with --init"
        )


class Trainer:
    """Runs ``cfg.iters`` iterations of ``step_fn`` (fewer with ``fit_schedule``) with validation, logging and
    exact resume."""

    def __init__(
        self,
        model,
        cfg: TrainConfig,
        data: Data,
        out_dir,
        device: str = "cpu",
        step_fn: StepFn | None = None,
        resume: bool = False,
        progress: bool = True,
        extra_modules: dict[str, torch.nn.Module] | None = None,
    ):
        # amp_cpu "auto" is decided once, here (by a probe of this model's step where the CPU computes bfloat16), and
        # saved with the run, so that a resume computes alike
        probe_amp = cfg.amp_cpu == "auto" and device == "cpu" and cpu_has_bf16() and not resume
        if cfg.amp_cpu == "auto" and not probe_amp:
            cfg = dataclasses.replace(cfg, amp_cpu=device == "cpu" and cpu_has_bf16())
        self.amp_probe: dict | None = None  # what the probe measured (run.json records it)
        self.model, self.cfg, self.data, self.device = model, cfg, data, device
        self.extra_modules = torch.nn.ModuleDict(extra_modules or {})
        if cfg.progress_weight and "progress" not in self.extra_modules:
            if model.config.interaction == "dense":
                raise ConfigError(
                    "progress_weight: the progress monitor reads the aligned state, which the dense variant has not"
                )
            self.extra_modules["progress"] = ProgressMonitor(model.config.hidden_size).to(device)
        self.out = Path(out_dir)
        self.rank, self.world = init_from_env(device)
        self.task = get_task(cfg.dataset)
        self.step_fn = step_fn or self.finetune_step
        self.progress = progress
        self.env = env_for(data, cfg.max_steps, model)
        self.train_eps = [ep for split in cfg.train_splits for ep in data.splits[split]]
        if cfg.batch_size > len(self.train_eps) >= self.world:  # larger batches only repeat episodes
            capped = len(self.train_eps) - len(self.train_eps) % self.world
            if self.rank == 0:
                print(
                    f"qad: note: batch size {cfg.batch_size} capped at {capped}, the number of training episodes",
                    file=sys.stderr,
                    flush=True,
                )
            cfg = self.cfg = dataclasses.replace(cfg, batch_size=capped)
        if cfg.batch_size % self.world:
            raise ConfigError(f"batch size {cfg.batch_size} does not split over {self.world} processes")
        self.sampler = EpisodeSampler(len(self.train_eps), cfg.batch_size, cfg.seed)
        self.trained = torch.nn.ModuleList([model, self.extra_modules])
        self.optimizer, self.scheduler = make_optimizer(self.trained, cfg)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.iter = 0
        self.best: dict | None = None
        self.nonfinite, self.nonfinite_run = 0, 0  # skipped steps: in all, and in a row now
        self.finished_by: str | None = None  # why the run ended (FINISHED_BY), once last/ says so
        self.ema = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay else None
        self._tb: Any = None  # a SummaryWriter once the first record is logged
        self._purge_step: int | None = None
        if self.rank == 0:
            for note in recover_checkpoints(self.out):
                print(f"qad: note: {note}", file=sys.stderr, flush=True)
        barrier()
        if probe_amp and self.world > 1:  # one decision for every process: the CPU's, as without a probe
            cfg = self.cfg = dataclasses.replace(cfg, amp_cpu=True)
        elif probe_amp:
            self.amp_probe = probe_cpu_autocast(self)
            cfg = self.cfg = dataclasses.replace(cfg, amp_cpu=self.amp_probe["bf16"])
            probe = self.amp_probe
            print(
                f"qad: note: bfloat16 autocast {'on' if probe['bf16'] else 'off'}: a training step of this model takes "
                f"{probe['bf16_s']:.3f} s under it against {probe['fp32_s']:.3f} s in FP32 (probe of "
                f"{probe['episodes']} episodes, spread {probe['spread']:.0%})",
                file=sys.stderr,
                flush=True,
            )
        if resume:
            self._resume()
        elif self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            cfg.save(self.out / "train_config.json")

    # ----------------------------------------------------------------- steps
    def finetune_step(self, batch: list[Episode], it: int) -> tuple[torch.Tensor | float, dict]:
        """Imitation (teacher forcing x ml_weight) plus, for DAgger, a sampled rollout supervised by the expert."""
        loss: torch.Tensor | float = 0.0
        logs: dict = {}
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
        if self.iter < self.total_iters:  # a step that would not fit in memory is refused before it is allocated
            check_batch_memory(self, cfg.batch_size // self.world)
        bar = self._progress_bar()
        t0, start_iter = time.time(), self.iter
        fit_mark = (t0, start_iter)  # the pace window of --fit-schedule
        while self.iter < self.total_iters:
            if self._stopping(t0):
                break
            logs = self._train_step(t0)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss="skipped" if logs["loss"] is None else f"{logs['loss']:.3f}")
            if (self.iter % cfg.log_every == 0 or self.iter == self.total_iters) and not self.nonfinite_run:
                self.log(dict(logs, iter=self.iter, elapsed=round(time.time() - t0, 2)))
            validates = bool(cfg.val_every and (self.iter % cfg.val_every == 0 or self.iter == self.total_iters))
            saves = (
                bool(cfg.checkpoint_every and self.iter % cfg.checkpoint_every == 0) or self.iter == self.total_iters
            )
            if (validates or saves) and self.nonfinite_run:  # weights that just gave a NaN: neither validated nor saved
                if self.iter >= self.total_iters:
                    self._diverged(f"its last {self.nonfinite_run} step(s) were non-finite")
                self.log({"iter": self.iter, "not_validated_or_saved": "the step before was non-finite"})
                continue
            if validates:
                self.validate()
            if (
                cfg.fit_schedule
                and self.iter < self.total_iters
                and (validates if cfg.val_every else (self.iter - start_iter) % 20 == 0)
            ):
                now = time.time()
                self._fit_schedule(now - t0, now - fit_mark[0], self.iter - fit_mark[1], bar)
                fit_mark = (now, self.iter)
            if validates or saves:
                self.save("last", finished_by=self._finished_by())
        if bar is not None:
            bar.close()
        return {"iter": self.iter, "best": self.best, "finished_by": self.finished_by or self._finished_by()}

    def _finished_by(self) -> str | None:
        """Why the run ends here (its iterations done, its plateau reached), None while it goes on."""
        if self.iter >= self.total_iters:
            return "iters"
        if self.plateaued() and self.best is not None:
            return "plateau"
        return None

    def _progress_bar(self):
        if not (self.progress and self.rank == 0):
            return None
        from tqdm import tqdm

        return tqdm(
            total=self.total_iters, initial=self.iter, desc=f"train {self.out.name}", unit="it", dynamic_ncols=True
        )

    def _stopping(self, t0: float) -> bool:
        """Whether the run stops before its next step: at its plateau, or past its time budget (then validated and
        checkpointed)."""
        cfg = self.cfg
        if self.plateaued() and self.best is not None:
            self.log({"iter": self.iter, "stopped": "plateau", "best_iter": self.best["iter"]})
            if self.finished_by != "plateau" and not self.nonfinite_run:  # last/ saved before it was known
                self.save("last", finished_by="plateau")
            return True
        if cfg.time_budget_s is not None and time.time() - t0 > cfg.time_budget_s:
            self.log({"iter": self.iter, "stopped": "time budget", "elapsed": round(time.time() - t0, 2)})
            if self.nonfinite_run:
                self._diverged(f"the time budget ran out after {self.nonfinite_run} non-finite step(s)")
            self.validate()
            self.save("last", finished_by="time_budget")
            return True
        return False

    def _train_step(self, t0: float) -> dict:
        """One iteration: a batch, a step (or a skipped non-finite one, counted), ``self.iter`` advanced; its logs."""
        cfg = self.cfg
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
                self._diverged(
                    f"{self.nonfinite_run} non-finite steps in a row (max_nonfinite_steps "
                    f"{cfg.max_nonfinite_steps}; last: {skipped})"
                )
        return logs

    def plateaued(self) -> bool:
        """``patience`` validations in a row since best/ have not beaten it (from the iterations alone, so a
        resumed run decides as the uninterrupted one would)."""
        cfg = self.cfg
        if not (cfg.patience and cfg.val_every and self.best):
            return False
        return self.iter - int(self.best["iter"]) >= cfg.patience * cfg.val_every

    def _step(self, batch: list[Episode]) -> dict | str:
        """One optimizer step on ``batch``: the step function's logs, or why the step was skipped (a string)."""
        cfg = self.cfg
        self.optimizer.zero_grad(set_to_none=True)
        try:
            with self._autocast():
                loss, logs = self.step_fn(batch, self.iter)
        except NonFiniteStep as exc:
            self._all_finite(math.nan)  # the other processes learn it at their loss check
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
        raise RunFault(
            f"{self.out}: training diverged at iteration {self.iter}: {why}; "
            + (f"{' and '.join(n + '/' for n in kept)} kept as they were" if kept else "no checkpoint written")
        )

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
        schedule.fit(self.iter, max(self.iter + 1, min(schedule.planned, affordable)))  # one object, every group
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
            summary, _, preds = evaluate_split(
                self.model,
                self.data,
                split,
                max_steps=cfg.max_steps,
                max_episodes=cfg.val_max_episodes,
                rank=self.rank,
                world=self.world,
                subset=cfg.val_subset,
            )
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

    def save(self, name: str, resumable: bool = True, finished_by: str | None = None) -> None:
        """Write ``out/name``; a checkpoint that is not ``resumable`` (best/, a finished last/: ``finished_by`` one
        of ``FINISHED_BY``) leaves the optimizer's moments out, and shares best/'s model file when it holds the same
        weights. ``last/`` records whether the run has finished, and why."""
        resumable = resumable and finished_by is None
        barrier()
        if self.rank == 0:
            ended = {"finished": finished_by is not None, **({"finished_by": finished_by} if finished_by else {})}
            state = {
                "iter": self.iter,
                "sampler": self.sampler.state(),
                "scheduler": self.scheduler.state_dict(),
                "best": self.best,
                "train_config": self.cfg.to_dict(),
                "nonfinite_steps": self.nonfinite,
                "param_layout": PARAM_LAYOUT,
                **(ended if name == "last" else {}),
            }
            extra = {"generator.sample": self.gen.get_state()}
            extra.update({f"module.{k}": v.detach().cpu().clone() for k, v in self.extra_modules.state_dict().items()})
            if self.ema is not None and resumable:
                extra.update({f"ema.{k}": v for k, v in self.ema.shadow.items()})
            same = (
                self.out / "best"
                if name != "best" and self.best and self.best["iter"] == self.iter and self.ema is None
                else None
            )
            save_checkpoint(
                self.out / name, self.model, self.optimizer if resumable else None, state, extra, same_weights_as=same
            )
        if name == "last":
            self.finished_by = finished_by
        barrier()

    def _resume(self) -> None:
        last = self.out / "last"
        check_param_layout(last)
        state, extra = load_checkpoint(last, self.optimizer)  # the model itself was built from last/
        try:
            self.iter = int(state["iter"])
            self.sampler.load(state["sampler"])
            self.scheduler.load_state_dict(state["scheduler"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(last / "trainer_state.json", f"bad trainer state: {exc!r}") from None
        self.best = state.get("best")
        self.nonfinite = int(state.get("nonfinite_steps", 0))
        self.finished_by = state.get("finished_by")
        if self.rank == 0:
            self._trim_log()
        self._purge_step = self.iter + 1  # TensorBoard drops the steps >= this
        if "generator.sample" in extra:
            self.gen.set_state(extra["generator.sample"])
        if self.ema is not None:
            missing = [k for k in self.ema.shadow if f"ema.{k}" not in extra]
            if missing:
                raise ConfigError(f"{last}: no weight average to resume (ema_decay {self.cfg.ema_decay} needs it)")
            self.ema.shadow = {k: extra[f"ema.{k}"].float().clone() for k in self.ema.shadow}
        modules = {k[len("module.") :]: v for k, v in extra.items() if k.startswith("module.")}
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
                late = (
                    isinstance(record, dict)
                    and isinstance(record.get("iter"), (int, float))
                    and record["iter"] > self.iter
                )
            except ValueError:
                late = True
            if late:
                dropped += 1
            else:
                kept.append(line)
        if dropped:
            atomic_write_text(path, "".join(k + "\n" for k in kept))
