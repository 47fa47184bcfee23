"""`qad demo`: the whole pipeline on the built-in world, on a laptop CPU, in minutes."""

from __future__ import annotations

from .common import positive_int, seed_int


def register(sub) -> None:
    from ..demo import DISTILL_ITERS, TEACHER_ITERS

    p = sub.add_parser(
        "demo",
        help="a teacher, its distilled student and the same student without it: evaluated, measured, reported",
        description="On the built-in world (its full size: 40 training houses; built once and cached, about 2 "
        "CPU minutes): a QAD teacher, a student distilled from it (NTD + policy KL) and the same student trained "
        "without the teacher for as long, from the shipped weights (qad/demo_weights, checked by sha256) or, with "
        "--from-scratch, trained here; all three evaluated live on the test split (2112 episodes in 8 houses no "
        "model trained on or was chosen on) beside a random walk, each comparison paired with its 95 percent interval, "
        "the learning curves drawn, Params/GFLOPs/steps-per-second measured, report.md and report.html written "
        "with every picture and an episode viewer page. A second run reuses what the first built.",
    )
    p.add_argument("--out", default="runs/demo", metavar="RUN_DIR", help="run directory (default runs/demo)")
    p.add_argument(
        "--from-scratch",
        action="store_true",
        help="train the three models here with the shipped weights' recipe instead of loading them "
        "(the shipped set's training took 53 min, each run on one core: its MANIFEST.json)",
    )
    p.add_argument(
        "--iters",
        type=positive_int,
        default=None,
        help=f"with --from-scratch: teacher training iterations (default {TEACHER_ITERS}, the shipped recipe)",
    )
    p.add_argument(
        "--distill-iters",
        type=positive_int,
        default=None,
        help=f"with --from-scratch: student fine-tuning iterations (default {DISTILL_ITERS}); distillation "
        "pretraining and the student without the teacher scale with it as in the shipped recipe (each shipped model "
        "trained to its plateau)",
    )
    p.add_argument(
        "--data-root",
        default=None,
        metavar="DIR",
        help="dataset root to run on (default: the built-in world); implies --from-scratch",
    )
    p.add_argument(
        "--seed",
        type=seed_int,
        default=0,
        help="seed of the random walk, and of training with --from-scratch (default 0)",
    )
    p.add_argument(
        "--weights",
        default=None,
        metavar="DIR",
        help="the shipped-weights folder to use, or to write with --pack-weights (default: qad/demo_weights)",
    )
    p.add_argument(
        "--pack-weights",
        default=None,
        metavar="RUN_DIR",
        help="instead of a demo: write the shipped weights from a finished --from-scratch RUN_DIR (its teacher, "
        "student and student-alone runs) into --weights",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bars (they are off anyway when stderr is not a terminal)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    if args.pack_weights:
        from .. import shipped

        dest = args.weights or shipped.SHIPPED
        manifest = shipped.pack(args.pack_weights, dest)
        print(f"wrote {dest} ({manifest['bytes'] / 1e6:.1f} MB): " + ", ".join(manifest["models"]))
        return 0
    from ..demo import run as run_demo
    from ..train.rundir import check_folder_not_input, check_out_folder

    check_folder_not_input(args.out, inputs=[args.data_root, args.weights])  # before the weights are checked
    check_out_folder(args.out, "demo")
    run_demo(
        args.out,
        iters=args.iters,
        distill_iters=args.distill_iters,
        seed=args.seed,
        data_root=args.data_root,
        progress=not args.no_progress and sys.stderr.isatty(),
        from_scratch=args.from_scratch,
        weights=args.weights,
    )
    return 0
