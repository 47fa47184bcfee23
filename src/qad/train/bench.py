"""Training throughput: iterations/s, samples/s and peak memory of the Trainer's own optimiser step, per preset
and device (``qad bench train``).

Each preset gets a fresh model (random text encoder weights: speed does not depend on them) and a Trainer in a
scratch directory; ``warmup`` untimed steps, then ``iters`` timed ones on the training split's batches as the
EpisodeSampler draws them. On CUDA the device is synchronised around the timed steps and the peak is
``torch.cuda.max_memory_allocated`` over them; on CPU the peak is the process's maximum resident set size
(``ru_maxrss``, the whole process since it started: data, every preset measured before, the interpreter).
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
    from ..data.root import resolve_data_root
    from ..models import Navigator, get_config
    from .config import TrainConfig, train_options
    from .data import load_data
    from .tasks import get_task
    from .trainer import Trainer, seed_everything

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device is available")
    root = resolve_data_root(data_root)
    task = get_task(dataset)
    options = {
        **train_options(train_config),
        "dataset": dataset,
        "batch_size": batch_size,
        "seed": seed,
        "iters": warmup + iters,
        "val_every": 0,
        "log_every": 10**6,
        "max_steps": max_steps or task.max_steps,
    }
    options.pop("time_budget_s", None)
    cfg = TrainConfig.from_dict(options, "bench train")
    data = load_data(root, dataset, list(cfg.train_splits), progress=False)
    result: dict[str, Any] = {
        "protocol": {
            "data_root": str(root),
            "dataset": dataset,
            "train_splits": list(cfg.train_splits),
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
            "peak_memory": "cuda: max_memory_allocated over the timed steps; cpu: process max RSS (ru_maxrss)",
        },
        "runs": [],
    }
    if device.startswith("cuda"):
        result["protocol"]["gpu"] = torch.cuda.get_device_name(device)
    for name in presets:
        seed_everything(seed)
        changes = {"img_feat_dim": data.features.dim, "text_init": False}
        if data.objects is not None:
            changes["obj_feat_dim"] = data.objects.dim
        model = Navigator(get_config(name, **changes)).to(device)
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
        result["runs"].append(
            {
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
        )
        del trainer, model
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
    return result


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
