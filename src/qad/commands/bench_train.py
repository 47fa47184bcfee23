"""``qad bench train``: training iterations/s, samples/s and peak memory per preset and device; with ``--teacher``,
a distillation iteration's cost over a plain one of the same student (teacher cache on and off)."""

from __future__ import annotations

import json
from pathlib import Path

from .common import DATASET_CHOICES, nonnegative_int, positive_int, seed_int


def register_bench(bench) -> None:
    p = bench.add_parser(
        "train",
        help="training iterations/s, samples/s and peak memory per preset",
        description="A few timed optimiser steps of the Trainer (after warm-up) per preset, on "
        "the built-in world or --data-root; random weights. JSON with --out.",
    )
    p.add_argument("--presets", nargs="+", metavar="NAME", default=["teacher-small", "student-small"])
    p.add_argument("--data-root", metavar="DIR", default=None, help="dataset root (default: the built-in world)")
    p.add_argument("--dataset", choices=DATASET_CHOICES, default="r2r")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--batch-size", type=positive_int, default=8)
    p.add_argument("--iters", type=positive_int, default=5, help="timed iterations (default 5)")
    p.add_argument("--warmup", type=nonnegative_int, default=2, help="untimed iterations first (default 2)")
    p.add_argument(
        "--train-config",
        metavar="PRESET|FILE",
        default=None,
        help="training options (a recipe of `qad models`, or a JSON file); batch and iterations from the flags",
    )
    p.add_argument("--max-steps", type=positive_int, default=None, help="episode length (default: the task's)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument(
        "--teacher",
        metavar="PRESET",
        default=None,
        help="instead: the distillation/plain iteration cost ratio of each --presets student distilled from this "
        "teacher (random weights), with the teacher cache and without, interleaved on the same batches",
    )
    p.add_argument("--repeats", type=positive_int, default=3, help="with --teacher: timed passes (default 3)")
    p.add_argument("--out", metavar="JSON", default=None, help="also write the results as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..errors import ConfigError
    from ..models.config import list_presets
    from ..paths import atomic_write_text
    from ..train.bench import bench_train, distill_cost, distill_table, markdown_table

    unknown = [
        name for name in [*args.presets, *([args.teacher] if args.teacher else [])] if name not in list_presets()
    ]
    if unknown:
        raise ConfigError(f"unknown preset(s) {', '.join(unknown)}: choose from {', '.join(list_presets())}")
    if args.out:  # before the benchmark: a bad --out fails first, in one line, and never over what it reads
        from ..train.rundir import check_not_input, check_out_file

        check_not_input(args.out, inputs=[args.train_config], roots=[args.data_root])
        check_out_file(args.out)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.teacher:
        result = distill_cost(
            args.presets,
            args.teacher,
            args.data_root,
            args.dataset,
            args.device,
            args.batch_size,
            args.iters,
            args.warmup,
            args.train_config,
            args.seed,
            args.max_steps,
            args.repeats,
        )
        proto = result["protocol"]
        print(
            f"Distillation against plain training ({proto['train_alg']}, batch {proto['batch_size']}, "
            f"{proto['timed_iters']} timed iterations x {proto['repeats']} repeats after {proto['warmup_iters']} "
            f"warm-up, interleaved) on {proto['data_root']} ({proto['dataset']}), torch {proto['torch']}, "
            f"{proto['threads']} threads; teacher cache in memory, the first epoch filling it.\n"
        )
        print(distill_table(result))
        if args.out:
            atomic_write_text(Path(args.out), json.dumps(result, indent=2) + "\n")
        return 0
    result = bench_train(
        args.presets,
        args.data_root,
        args.dataset,
        args.device,
        args.batch_size,
        args.iters,
        args.warmup,
        args.train_config,
        args.seed,
        args.max_steps,
    )
    proto = result["protocol"]
    print(
        f"Training steps ({proto['train_alg']}, batch {proto['batch_size']}, {proto['timed_iters']} timed after "
        f"{proto['warmup_iters']} warm-up) on {proto['data_root']} ({proto['dataset']}), torch {proto['torch']}, "
        f"{proto['threads']} threads.\n"
    )
    print(markdown_table(result))
    if args.out:
        atomic_write_text(Path(args.out), json.dumps(result, indent=2) + "\n")
    return 0
