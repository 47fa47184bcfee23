"""`qad reproduce`: the paper's tables (interaction designs, core ablations, distillation targets) from nothing."""

from __future__ import annotations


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
        default="small",
        help="iterations per stage: tiny (smoke test), small (CPU, hours), full (GPU)",
    )
    p.add_argument("--seeds", type=seed_int, nargs="+", default=[0], help="seeds; several give mean and std")
    p.add_argument("--student-config", default="student-small", metavar="PRESET|FILE")
    p.add_argument("--out", default="runs/reproduce", metavar="RUN_DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..pipeline import run_reproduce
    from .common import resolve_data_root

    run_reproduce(
        resolve_data_root(args.data_root), args.out, args.budget, args.seeds, args.dataset, args.student_config
    )
    return 0
