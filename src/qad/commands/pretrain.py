"""`qad pretrain`: proxy-task pretraining (MLM, SAP; OG for goal-oriented data) on expert trajectories."""

from __future__ import annotations

from .train import add_train_args


def register(sub) -> None:
    p = sub.add_parser(
        "pretrain",
        help="pretrain a navigator with MLM and SAP on expert trajectories",
        description="Proxy-task pretraining on the reference paths of the training split: masked "
        "language modelling conditioned on the trajectory and single-step action prediction, "
        "mixed by --tasks ratios; validated by greedy navigation. Fine-tune with "
        "`qad train --init RUN_DIR`.",
    )
    add_train_args(p, default_iters=2000)
    p.add_argument(
        "--tasks", nargs="+", default=None, metavar="TASK=RATIO", help="task mix, e.g. mlm=1 sap=1 (default)"
    )
    p.set_defaults(func=lambda args: run(args, p))


def run(args, parser=None) -> int:
    from ..train.stages import pretrain_modules, pretrain_step_factory
    from .train import run_stage

    run_stage(args, parser, "pretrain", step_factory=pretrain_step_factory(), modules_fn=pretrain_modules)
    return 0
