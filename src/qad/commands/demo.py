"""`qad demo`: the whole pipeline on the built-in world, on a laptop CPU, in minutes."""

from __future__ import annotations

from .common import positive_int, seed_int


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="build the world, train a teacher, distil a student, evaluate, report",
        description="From nothing: build the built-in world, train a small QAD teacher, distil a "
        "small student (NTD + policy KL), evaluate both on val_unseen beside a random walk, measure "
        "Params/GFLOPs/steps-per-second, and write report.md and report.html with every picture. "
        "A second run reuses what the first built.",
    )
    p.add_argument("--out", default="runs/demo", metavar="RUN_DIR", help="run directory (default runs/demo)")
    p.add_argument("--iters", type=positive_int, default=60, help="teacher training iterations (default 60)")
    p.add_argument("--distill-iters", type=positive_int, default=60, help="student fine-tuning iterations (default 60)")
    p.add_argument(
        "--data-root",
        default=None,
        metavar="DIR",
        help="dataset root to run on (default: the built-in world, built once and cached)",
    )
    p.add_argument("--seed", type=seed_int, default=0)
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bars (they are off anyway when stderr is not a terminal)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from ..demo import run as run_demo

    run_demo(
        args.out,
        iters=args.iters,
        distill_iters=args.distill_iters,
        seed=args.seed,
        data_root=args.data_root,
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    return 0
