"""Training throughput: iterations/s, samples/s and peak memory of the Trainer's own optimiser step, per preset
and device (``qad bench train``).

Each preset gets a fresh model (random text encoder weights: speed does not depend on them) and a Trainer in a
scratch directory; ``warmup`` untimed steps, then ``iters`` timed ones on the training split's batches as the
EpisodeSampler draws them. On CUDA the device is synchronised around the timed steps and the peak is
``torch.cuda.max_memory_allocated`` over them; on CPU the peak is the process's maximum resident set size
(``ru_maxrss``, the whole process since it started: data, every preset measured before, the interpreter).

``distill_cost`` (``qad bench train --teacher PRESET``): what a distillation iteration costs over a plain training
iteration of the same student on the same batch. Three trainers of one student (the same initial weights): plain
training, distillation with the teacher cache (``teacher_cache``, in memory) and distillation with the teacher
online (the cache off), the teacher a frozen model of the preset with random weights. After ``warmup`` steps of each,
every timed batch is stepped by the three in turn (the order rotating, so a load from elsewhere on the machine falls
on all three alike): once while the cache fills (the cached trainer's first epoch, the teacher online and its outputs
stored: ``fill``), then ``repeats`` times reading it; each pass gives the ratios of the summed seconds.
"""

from __future__ import annotations

import platform
import resource
import tempfile
import time
from typing import Any

import torch

from ..errors import ConfigError


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _protocol(root, dataset: str, cfg, train_config, batch_size: int, warmup: int, iters: int, device: str) -> dict:
    """The fields every training benchmark records: data, recipe, batch, steps, precision, torch and machine."""
    protocol: dict[str, Any] = {
        "data_root": str(root),
        "dataset": dataset,
        "train_alg": cfg.train_alg,
        "batch_size": batch_size,
        "warmup_iters": warmup,
        "timed_iters": iters,
        "train_config": train_config,
        "amp": cfg.amp if device.startswith("cuda") else cfg.amp_cpu,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "weights": "random (text_init=False)",
    }
    if device.startswith("cuda"):
        protocol["gpu"] = torch.cuda.get_device_name(device)
    return protocol


def _widths(data) -> dict[str, Any]:
    """The random-weight model changes that fit ``data``'s feature files."""
    changes: dict[str, Any] = {"img_feat_dim": data.features.dim, "text_init": False}
    if data.objects is not None:
        changes["obj_feat_dim"] = data.objects.dim
    return changes


def bench_train(
    presets,
    data_root=None,
    dataset: str = "r2r",
    device: str = "cpu",
    batch_size: int = 8,
    iters: int = 5,
    warmup: int = 2,
    train_config: str | None = None,
    seed: int = 0,
    max_steps: int | None = None,
) -> dict:
    """``{"protocol": {...}, "runs": [{preset, device, iters_per_s, samples_per_s, peak_memory_mb, ...}]}``."""
    _check_device(device)
    root, cfg, data = _bench_data(data_root, dataset, batch_size, train_config, seed, max_steps, warmup + iters)
    result: dict[str, Any] = {
        "protocol": {
            **_protocol(root, dataset, cfg, train_config, batch_size, warmup, iters, device),
            "train_splits": list(cfg.train_splits),
            "peak_memory": "cuda: max_memory_allocated over the timed steps; cpu: process max RSS (ru_maxrss)",
        },
        "runs": [],
    }
    for name in presets:
        result["runs"].append(_train_preset(name, cfg, data, device, seed, warmup, iters))
    return result


def _bench_data(data_root, dataset: str, batch_size: int, train_config, seed: int, max_steps, iters: int):
    """The data root, the TrainConfig (``train_config``'s recipe over the benchmark's batch, seed and ``iters``; no
    validation, no time budget) and the loaded training data of a training benchmark."""
    from ..data.root import resolve_data_root
    from .config import TrainConfig, train_options
    from .data import load_data
    from .tasks import get_task

    root = resolve_data_root(data_root)
    task = get_task(dataset)
    options = {
        **train_options(train_config),
        "dataset": dataset,
        "batch_size": batch_size,
        "seed": seed,
        "iters": iters,
        "val_every": 0,
        "log_every": 10**6,
        "max_steps": max_steps or task.max_steps,
    }
    options.pop("time_budget_s", None)
    cfg = TrainConfig.from_dict(options, "bench train")
    data = load_data(root, dataset, list(cfg.train_splits), progress=False)
    return root, cfg, data


def _check_device(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device is available")


def _train_preset(name: str, cfg, data, device: str, seed: int, warmup: int, iters: int) -> dict:
    """One preset's row: ``warmup`` untimed then ``iters`` timed optimiser steps of a fresh model, the peak memory."""
    from ..models import Navigator, get_config
    from .trainer import Trainer, seed_everything

    seed_everything(seed)
    model = Navigator(get_config(name, **_widths(data))).to(device)
    with tempfile.TemporaryDirectory(prefix="qad-bench-train-") as out:
        trainer = Trainer(model, cfg, data, out, device=device, progress=False)
        model.train()
        batches = [[trainer.train_eps[i] for i in trainer.sampler.next()] for _ in range(warmup + iters)]
        skipped = 0
        for batch in batches[:warmup]:
            skipped += isinstance(trainer._step(batch), str)
        _sync(device)
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats(device)
        start = time.perf_counter()
        for batch in batches[warmup:]:
            skipped += isinstance(trainer._step(batch), str)
        _sync(device)
        seconds = time.perf_counter() - start
    if device.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    row = {
        "preset": name,
        "device": device,
        "params": sum(p.numel() for p in model.parameters()),
        "batch_size": trainer.cfg.batch_size,
        "timed_iters": iters,
        "seconds": seconds,
        "iters_per_s": iters / seconds,
        "samples_per_s": iters * trainer.cfg.batch_size / seconds,
        "peak_memory_mb": peak,
        "skipped_steps": skipped,
    }
    del trainer, model
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return row


def markdown_table(result: dict) -> str:
    rows = [
        "| preset | device | Params (M) | batch | iters/s | samples/s | peak memory (MB) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in result["runs"]:
        rows.append(
            f"| {r['preset']} | {r['device']} | {r['params'] / 1e6:.2f} | {r['batch_size']} "
            f"| {r['iters_per_s']:.2f} | {r['samples_per_s']:.1f} | {r['peak_memory_mb']:.0f} |"
        )
    return "\n".join(rows)


def _timed_step(trainer, batch, device: str, stats: dict) -> float:
    """Seconds of one optimiser step of ``trainer`` on ``batch``; ``stats`` counts skipped steps and keeps the
    teacher cache's hits and misses from the step's logs."""
    _sync(device)
    start = time.perf_counter()
    logs = trainer._step(batch)
    _sync(device)
    took = time.perf_counter() - start
    if isinstance(logs, str):
        stats["skipped_steps"] += 1
    elif "teacher_cache_hits" in logs:
        stats.update({k: v for k, v in logs.items() if k.startswith("teacher_cache")})
    return took


def _interleaved(trainers: dict, batches: list, device: str, stats: dict) -> dict[str, float]:
    """Seconds per iteration of each trainer over ``batches``, each batch stepped by all of them in turn (the order
    rotating from batch to batch)."""
    kinds = list(trainers)
    total = dict.fromkeys(kinds, 0.0)
    for i, batch in enumerate(batches):
        for kind in kinds[i % len(kinds) :] + kinds[: i % len(kinds)]:
            total[kind] += _timed_step(trainers[kind], batch, device, stats)
    return {kind: t / len(batches) for kind, t in total.items()}


def _distill_trainers(student, frozen, cfg, data, out: str, device: str) -> dict:
    """Three trainers of fresh copies of ``student()`` in ``out``: plain training, distillation from ``frozen``
    with the teacher cache in memory (``cached``) and with it off (``online``); all in training mode."""
    import dataclasses

    from .stages import distill_step_factory, projection_for
    from .trainer import Trainer

    trainers = {"plain": Trainer(student(), cfg, data, f"{out}/plain", device=device, progress=False)}
    for kind, mode in (("cached", "memory"), ("online", "off")):
        model = student()
        trainer = Trainer(
            model,
            dataclasses.replace(cfg, teacher_cache=mode),
            data,
            f"{out}/{kind}",
            device=device,
            progress=False,
            extra_modules=projection_for(model, frozen),
        )
        trainer.step_fn = distill_step_factory(frozen)(trainer)
        trainers[kind] = trainer
    for trainer in trainers.values():
        trainer.model.train()
    return trainers


def _distill_seconds(trainers: dict, warmup: int, iters: int, repeats: int, device: str):
    """``(first, seconds, stats)``: seconds per iteration of each trainer over the cache's first epoch (``first``)
    and over each of the ``repeats`` passes reading it (``seconds[kind]``), after ``warmup`` steps of each."""
    plain = trainers["plain"]
    batches = [[plain.train_eps[i] for i in plain.sampler.next()] for _ in range(warmup + iters)]
    stats: dict[str, Any] = {"skipped_steps": 0}
    for batch in batches[:warmup]:
        for trainer in trainers.values():
            _timed_step(trainer, batch, device, stats)
    # the cached trainer's first epoch (every episode missing: the teacher online, its outputs stored), then
    # the repeats reading the cache
    first = _interleaved(trainers, batches[warmup:], device, stats)
    seconds: dict[str, list[float]] = {kind: [] for kind in trainers}
    for _ in range(repeats):
        for kind, t in _interleaved(trainers, batches[warmup:], device, stats).items():
            seconds[kind].append(t)
    return first, seconds, stats


def _distill_row(name: str, teacher: str, device: str, batch_size: int, first: dict, seconds: dict, stats: dict):
    """One student's row of ``distill_cost``: medians of the seconds per iteration, the ratios over plain."""
    import statistics

    ratios = {kind: [d / p for d, p in zip(seconds[kind], seconds["plain"])] for kind in ("cached", "online")}
    fill = first["cached"]
    return {
        "student": name,
        "teacher": teacher,
        "device": device,
        "batch_size": batch_size,
        "plain_s": statistics.median(seconds["plain"]),
        "cached_s": statistics.median(seconds["cached"]),
        "online_s": statistics.median(seconds["online"]),
        "fill_s": fill,
        "ratio_fill": fill / first["plain"],  # the first epoch's cost over plain training's, interleaved
        "seconds": seconds,
        **stats,  # skipped steps; the cache's misses fall in warm-up and fill only
        **{
            f"ratio_{kind}": {
                "median": statistics.median(r),
                "min": min(r),
                "max": max(r),
                "repeats": r,
            }
            for kind, r in ratios.items()
        },
    }


def distill_cost(
    students,
    teacher: str,
    data_root=None,
    dataset: str = "r2r",
    device: str = "cpu",
    batch_size: int = 8,
    iters: int = 5,
    warmup: int = 2,
    train_config: str | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    repeats: int = 3,
) -> dict:
    """``{"protocol": {...}, "runs": [{student, teacher, plain_s, cached_s, online_s, fill_s (per iteration, medians
    over repeats), ratio_cached / ratio_online: {median, min, max, repeats}}]}`` (see the module docstring)."""
    from ..models import Navigator, get_config
    from .stages import freeze
    from .trainer import seed_everything

    _check_device(device)
    if repeats < 1:
        raise ConfigError(f"--repeats {repeats}: at least 1")
    total = warmup + iters * (repeats + 1)
    root, cfg, data = _bench_data(data_root, dataset, batch_size, train_config, seed, max_steps, total)
    changes = _widths(data)
    result: dict[str, Any] = {
        "protocol": {
            **_protocol(root, dataset, cfg, train_config, batch_size, warmup, iters, device),
            "teacher": teacher,
            "repeats": repeats,
            "cache": "memory, float16 query slots",
        },
        "runs": [],
    }
    seed_everything(seed)
    frozen = freeze(Navigator(get_config(teacher, **changes)).to(device))
    for name in students:

        def student(name=name):
            seed_everything(seed)
            return Navigator(get_config(name, **changes)).to(device)

        with tempfile.TemporaryDirectory(prefix="qad-bench-distill-") as out:
            trainers = _distill_trainers(student, frozen, cfg, data, out, device)
            first, seconds, stats = _distill_seconds(trainers, warmup, iters, repeats, device)
        batch = trainers["plain"].cfg.batch_size
        result["runs"].append(_distill_row(name, teacher, device, batch, first, seconds, stats))
        del trainers
    return result


def distill_table(result: dict) -> str:
    rows = [
        "| student <- teacher | batch | plain s/it | distill cached s/it | distill online s/it "
        "| first epoch s/it (x plain) | cached / plain (median, min-max) | online / plain (median, min-max) |",
        "|---|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in result["runs"]:
        c, o = r["ratio_cached"], r["ratio_online"]
        rows.append(
            f"| {r['student']} <- {r['teacher']} | {r['batch_size']} | {r['plain_s']:.3f} | {r['cached_s']:.3f} "
            f"| {r['online_s']:.3f} | {r['fill_s']:.3f} ({r['ratio_fill']:.2f}x) "
            f"| {c['median']:.2f}x ({c['min']:.2f}-{c['max']:.2f}) "
            f"| {o['median']:.2f}x ({o['min']:.2f}-{o['max']:.2f}) |"
        )
    return "\n".join(rows)
