"""`qad reproduce`: the paper's tables (interaction designs, core ablations, distillation targets) from nothing."""

from __future__ import annotations

import re


def register(sub) -> None:
    from .common import DATASET_CHOICES, seed_int

    p = sub.add_parser(
        "reproduce",
        help="train teachers and student variants, evaluate, write paper-style tables",
        description="Teachers (QAD, DUET-style dense, shared queries, w/o NQG, w/o IQA; pretraining "
        "+ fine-tuning as the budget says) and students (NTD + KL, w/o NTD, w/o KL, w/o distillation, "
        "uniform NTD weights, MAGIC-style, NTD on global / local queries only), each evaluated on "
        "val_unseen, with Params/GFLOPs/steps-per-second; tables.md and tables.json in --out. "
        "Finished runs are reused, so a stopped reproduction continues.",
    )
    p.add_argument("--data-root", metavar="DIR", default=None, help="dataset root (default: the built-in world)")
    p.add_argument("--dataset", choices=DATASET_CHOICES, default="r2r")
    p.add_argument(
        "--budget",
        choices=("tiny", "small", "full"),
        default=None,
        help="iterations per stage: tiny (smoke test), small (CPU, hours), full (GPU); without it (and without "
        "--yes) the plan and its time estimate are printed and nothing runs",
    )
    p.add_argument("--yes", action="store_true", help="run the small budget's plan without --budget")
    p.add_argument("--seeds", type=seed_int, nargs="+", default=[0], help="seeds; several give mean and std")
    p.add_argument("--student-config", default="student-small", metavar="PRESET|FILE")
    p.add_argument("--out", default="runs/reproduce", metavar="RUN_DIR")
    p.set_defaults(func=run)


# seconds per training iteration on one CPU core, for the plan's estimate: the shipped demo-teacher's 600
# iterations took 390 s (qad/demo_weights/MANIFEST.json); evaluation and benchmarks come on top
SECONDS_PER_ITER = 0.65


def plan(budget: str, seeds) -> tuple[str, float]:
    """What ``qad reproduce --budget budget`` trains (one line per kind of run) and its estimated seconds."""
    from ..pipeline import BUDGETS, STUDENTS, TEACHERS

    b = BUDGETS[budget]
    teacher, student = b["pretrain"] + b["teacher"], b["distill_pretrain"] + b["student"]
    iters = len(seeds) * (len(TEACHERS) * teacher + len(STUDENTS) * student)
    text = (
        f"qad reproduce --budget {budget}, {len(seeds)} seed(s): {len(TEACHERS)} teachers of {teacher} iterations "
        f"and {len(STUDENTS)} students of {student} each, per seed: {iters} training iterations, about "
        f"{iters * SECONDS_PER_ITER / 60:.0f} min on one CPU core before evaluation (at {SECONDS_PER_ITER} s per "
        "iteration)"
    )
    return text, iters * SECONDS_PER_ITER


def own_entry(name: str) -> bool:
    """Whether ``name`` is an entry ``qad reproduce`` writes at the top of its ``--out``."""
    return name in ("configs", "tables.md", "tables.json") or re.fullmatch(r"seed\d+", name) is not None


def run(args) -> int:
    from ..errors import ConfigError
    from ..pipeline import run_reproduce
    from ..train.rundir import check_folder_not_input, check_out_folder
    from .common import resolve_data_root

    if args.budget is None:
        if not args.yes:
            for budget in ("tiny", "small", "full"):
                print(plan(budget, args.seeds)[0])
            raise ConfigError("qad reproduce trains for a long time: give --budget tiny|small|full, or --yes for small")
        args.budget = "small"
    twice = sorted({seed for seed in args.seeds if args.seeds.count(seed) > 1})
    if twice:  # before, `--seeds 1 1` reused seed 1's runs and reported a mean and std of 2 seeds, std 0
        raise ConfigError(f"--seeds: {', '.join(map(str, twice))} given twice; each seed is one sample of the mean")
    check_folder_not_input(args.out, inputs=[args.data_root])  # before the world is built or any run starts
    check_out_folder(args.out, "reproduce", layout=own_entry)
    run_reproduce(
        resolve_data_root(args.data_root), args.out, args.budget, args.seeds, args.dataset, args.student_config
    )
    return 0
