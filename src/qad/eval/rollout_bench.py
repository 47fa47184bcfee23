"""``qad bench rollout``: real-episode steps/s of navigators on a split, per backend, timed interleaved.

Every (model, backend) runs the same episodes, a batch at a time in strict alternation (batch k of the first
config, batch k of the second, ..., then batch k+1), so that load changes on a shared machine reach every config
alike; ``repeats`` passes over the episodes give each config as many totals, reported as their median and spread
((max - min) / median). A decision is one agent's step (at batch 1, one batch step); steps/s is decisions over the
seconds of every phase of the pass: text (instructions tokenised and encoded), panorama (the panorama encoder),
navigate (the decision step), inputs (all the agent does between the model's calls: panorama tokens, map update,
step inputs, the action) and env (reset and steps). The clock is ``cpu`` (``time.process_time``: this process's CPU
time, robust to other processes on the cores; meaningful at one thread) or ``wall``.

The backends are ``agent.engine.BACKENDS`` and ``eager`` (the training loop, ``agent.rollout.rollout``, phases
timed around the model's calls and the environment's). Each backend's predictions are compared with the first
backend's, episode by episode (``identical``).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ..errors import ConfigError

CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}


class _TimedModel:
    """A navigator whose three methods charge their time to ``times`` (the eager loop's phases)."""

    def __init__(self, model, times):
        self.model, self.times, self.config = model, times, model.config
        self.training = False

    def parameters(self):
        return self.model.parameters()

    def eval(self):
        self.model.eval()
        return self

    def _timed(self, phase, fn, *args):
        start = self.times.clock()
        out = fn(*args)
        self.times.seconds[phase] += self.times.clock() - start
        return out

    def encode_text(self, *args):
        return self._timed("text", self.model.encode_text, *args)

    def encode_panorama(self, *args):
        return self._timed("panorama", self.model.encode_panorama, *args)

    def navigate(self, x, return_attentions=False):
        return self._timed("navigate", self.model.navigate, x, return_attentions)


def _eager_rollout(model: _TimedModel, env, episodes, tokenizer):
    """The training loop's greedy rollout, its time split as the engine's (inputs: what the other phases leave)."""
    from ..agent.rollout import rollout

    times = model.times
    clock = times.clock
    reset, step = env.reset, env.step
    charged = [0.0]

    def timed(fn):
        def call(*args):
            start = clock()
            out = fn(*args)
            charged[0] += clock() - start
            return out

        return call

    before = dict(times.seconds)
    env.reset, env.step, env.teleport_walk = timed(reset), timed(step), timed(env.teleport_walk)
    start = clock()
    try:
        with torch.no_grad():
            res = rollout(model, env, episodes, tokenizer, mode="argmax")
    finally:
        del env.reset, env.step, env.teleport_walk
    total = clock() - start
    times.seconds["env"] += charged[0]
    model_time = sum(times.seconds[p] - before[p] for p in ("text", "panorama", "navigate"))
    times.seconds["inputs"] += total - charged[0] - model_time
    times.steps += len(res.steps)
    times.decisions += sum(int(s.active.sum()) for s in res.steps)
    times.episodes += len(episodes)
    return res


@dataclass
class _Config:
    model: str
    backend: str
    engine: Any
    compile_s: float
    passes: list = field(default_factory=list)  # one PhaseTimes per repeat
    trajectories: list = field(default_factory=list)


def _spread(values: list[float]) -> float:
    med = statistics.median(values)
    return (max(values) - min(values)) / med if med else 0.0


def _check_options(backends, threads: int, clock: str) -> None:
    """One line for a clock, thread count or backend list ``bench_rollout`` cannot measure."""
    from ..agent.engine import BACKENDS, check_backend

    if clock not in CLOCKS:
        raise ConfigError(f"clock {clock!r}: one of {', '.join(CLOCKS)}")
    if clock == "cpu" and threads != 1:
        raise ConfigError(
            f"--clock cpu with {threads} threads: CPU time sums the threads; use --clock cpu with 1 thread"
        )
    for backend in backends:
        if backend != "eager":
            check_backend(backend)
    if not backends or len(set(backends)) != len(backends):
        raise ConfigError(f"backends {list(backends)}: give each once, eager or one of {', '.join(BACKENDS)}")


def bench_rollout(
    models: dict,
    data,
    split: str = "val_unseen",
    backends=("eager", "torch", "onnxruntime"),
    batch_size: int = 1,
    repeats: int = 3,
    episodes: int | None = None,
    max_steps: int = 15,
    threads: int = 1,
    clock: str = "cpu",
) -> dict:
    """Real-episode steps/s of each of ``models`` (name -> navigator) on each backend, ``batch_size`` agents a
    batch, on ``episodes`` of ``split`` (default all; else evenly spread); ``data`` a ``qad.train.data.Data``.
    Returns the protocol, one row per (model, backend) and the ratios between models and between backends."""
    from ..agent.engine import Engine, PhaseTimes, greedy_rollout
    from ..agent.envs import env_for
    from .rollouts import validation_episodes

    _check_options(backends, threads, clock)
    torch.set_num_threads(threads)
    tick = CLOCKS[clock]
    eps = validation_episodes(data.splits[split], episodes, "spread")
    if not eps:
        raise ConfigError(f"split {split}: no episodes")
    envs = {name: env_for(data, max_steps, model) for name, model in models.items()}  # each its heading rule
    configs = []
    for name, model in models.items():
        model.eval()
        for backend in backends:
            start = time.perf_counter()
            engine = model if backend == "eager" else Engine(model, backend, threads=threads)
            configs.append(_Config(name, backend, engine, time.perf_counter() - start))
    batches = [eps[i : i + batch_size] for i in range(0, len(eps), batch_size)]

    def run(cfg: _Config, batch, times):
        if cfg.backend == "eager":
            return _eager_rollout(_TimedModel(cfg.engine, times), envs[cfg.model], batch, data.tokenizer)
        return greedy_rollout(cfg.engine, envs[cfg.model], batch, data.tokenizer, times=times)

    for cfg in configs:  # warm-up: one batch each, untimed
        run(cfg, batches[0], PhaseTimes(clock=tick))
    for rep in range(repeats):
        passes = [PhaseTimes(clock=tick) for _ in configs]
        for batch in batches:
            for cfg, times in zip(configs, passes):
                res = run(cfg, batch, times)
                if rep == 0:
                    cfg.trajectories.extend(res.trajectories)
        for cfg, times in zip(configs, passes):
            cfg.passes.append(times)
    return _report(configs, split, len(eps), batch_size, repeats, threads, clock, max_steps)


def _report(configs, split, n_episodes, batch_size, repeats, threads, clock, max_steps) -> dict:
    from ..agent.engine import PHASES

    rows = []
    first: dict[str, _Config] = {}
    for cfg in configs:
        ref = first.setdefault(cfg.model, cfg)
        rates = [t.decisions / t.total() for t in cfg.passes]
        phases = {p: statistics.median(1000 * t.seconds[p] / t.decisions for t in cfg.passes) for p in PHASES}
        rows.append(
            {
                "model": cfg.model,
                "backend": cfg.backend,
                "steps_per_s": statistics.median(rates),
                "steps_per_s_repeats": rates,
                "spread": _spread(rates),
                "ms_per_decision": statistics.median(1000 / r for r in rates),
                "phase_ms": phases,
                "decisions": cfg.passes[0].decisions,
                "batch_steps": cfg.passes[0].steps,
                "compile_s": round(cfg.compile_s, 2),
                "identical_to": ref.backend,
                "identical": sum(a == b for a, b in zip(cfg.trajectories, ref.trajectories)),
            }
        )
    ratios = []
    by = {(r["model"], r["backend"]): r for r in rows}
    models = list(dict.fromkeys(r["model"] for r in rows))
    backends = list(dict.fromkeys(r["backend"] for r in rows))

    def ratio(a, b, what):
        per = [x / y for x, y in zip(a["steps_per_s_repeats"], b["steps_per_s_repeats"])]
        ratios.append({"ratio": what, "median": statistics.median(per), "repeats": per, "spread": _spread(per)})

    for m in models:
        for be in backends[1:]:
            ratio(by[(m, be)], by[(m, backends[0])], f"{m}: {be} / {backends[0]}")
    for be in backends:
        for m in models[1:]:
            ratio(by[(models[0], be)], by[(m, be)], f"{be}: {models[0]} / {m}")
    return {
        "protocol": {
            "split": split,
            "episodes": n_episodes,
            "batch_size": batch_size,
            "repeats": repeats,
            "threads": threads,
            "clock": clock,
            "max_steps": max_steps,
            "order": "strict alternation: each batch of episodes runs on every (model, backend) in turn",
            "torch": torch.__version__,
            "onnxruntime": _ort_version(),
        },
        "rows": rows,
        "ratios": ratios,
    }


def _ort_version() -> str | None:
    try:
        import onnxruntime
    except ImportError:
        return None
    return str(onnxruntime.__version__)


def markdown(result: dict) -> str:
    """The rows as a markdown table, then the ratios (median over repeats and spread)."""
    from ..agent.engine import PHASES

    proto = result["protocol"]
    head = (
        f"| model | backend | batch | steps/s | spread | ms/decision | {' | '.join(PHASES)} | identical |\n"
        f"|---|---|---|---|---|---|{'---|' * len(PHASES)}---|"
    )
    lines = [head]
    for r in result["rows"]:
        phases = " | ".join(f"{r['phase_ms'][p]:.3f}" for p in PHASES)
        lines.append(
            f"| {r['model']} | {r['backend']} | {proto['batch_size']} | {r['steps_per_s']:.0f} | "
            f"{100 * r['spread']:.1f}% | {r['ms_per_decision']:.3f} | {phases} | "
            f"{r['identical']}/{proto['episodes']} ({r['identical_to']}) |"
        )
    lines.append("")
    lines += [f"- {x['ratio']}: {x['median']:.2f}x (spread {100 * x['spread']:.1f}%)" for x in result["ratios"]]
    return "\n".join(lines)
