"""`qad distill`: the two-stage teacher-student pipeline (NTD in pretraining, NTD + policy KL in fine-tuning)."""

from __future__ import annotations

from .common import nonnegative_int, unit_float
from .train import add_train_args


def register(sub) -> None:
    p = sub.add_parser(
        "distill",
        help="distil a trained teacher into a compact student (two stages)",
        description="Stage 1 (RUN_DIR/pretrain): the student's MLM + SAP losses plus NTD against "
        "the frozen teacher. Stage 2 (RUN_DIR/finetune): the student's imitation/DAgger loss plus "
        "alpha * NTD + (1 - alpha) * policy KL, the teacher scoring exactly the student's states. "
        "The final student lands in RUN_DIR/best/.",
    )
    add_train_args(p, default_iters=2000)
    p.set_defaults(config=None)  # the student's model is --student-config; --config is refused
    p.add_argument(
        "--teacher",
        default=None,
        metavar="RUN_DIR",
        help="trained teacher: a run (its best/ is used) or a checkpoint folder (e.g. qad/demo_weights/teacher); "
        "required, except with --resume (the teacher the run recorded)",
    )
    p.add_argument(
        "--pretrain-teacher",
        default=None,
        metavar="RUN_DIR",
        help="the teacher of stage 1: a pretrained teacher run (its best/, else last/), as the paper "
        "distils pretraining from the pretrained teacher (default: --teacher for both stages)",
    )
    p.add_argument("--student-config", default="student-small", metavar="PRESET|FILE")
    p.add_argument(
        "--pretrain-iters",
        type=nonnegative_int,
        default=None,
        help="iterations of the pretraining-distillation stage (default: --iters; 0 skips it)",
    )
    p.add_argument("--alpha", type=unit_float, default=None, help="NTD weight in L_D (default 0.5)")
    p.add_argument("--weighting", choices=("adaptive", "uniform"), default=None, help="NTD slot weights")
    p.add_argument(
        "--branches",
        nargs="+",
        choices=("local", "global"),
        default=None,
        help="which navigable queries NTD matches (default both)",
    )
    p.add_argument("--no-ntd", action="store_true", help="fine-tuning stage without NTD")
    p.add_argument("--no-kl", action="store_true", help="fine-tuning stage without policy KL")
    p.add_argument(
        "--method",
        choices=("ntd", "magic"),
        default=None,
        help="ntd: the paper's NTD + policy KL (default); magic: a MAGIC-style attention + feature + "
        "logit baseline in the fine-tuning stage",
    )
    p.add_argument(
        "--teacher-cache",
        choices=("auto", "memory", "disk", "off"),
        default=None,
        help="the teacher's outputs on teacher-forced states computed once and reused every epoch: in memory where "
        "they fit, else on disk under qad's cache (auto, the default), or off (the teacher runs every iteration); "
        "sampled (DAgger) rollouts always run it",
    )
    p.set_defaults(func=lambda args: run(args, p))


def run(args, parser=None) -> int:
    from ..errors import ConfigError
    from ..train.plan import plan_distill
    from ..train.runs import distill
    from .train import check_resume_flags, train_config_from_args

    if args.config is not None:
        raise ConfigError(
            f"qad distill names the student's model with --student-config: use --student-config "
            f"{args.config}, not --config"
        )
    if args.init is not None:
        raise ConfigError(
            "qad distill starts the student from its own pretraining stage: drop --init "
            "(--pretrain-iters 0 skips that stage)"
        )
    if args.resume:
        check_resume_flags(args, parser)
    options = distill_options(args)
    plan = plan_distill(
        args.out,
        args.teacher,
        args.student_config,
        train_config_from_args(args, None, options),
        None if args.pretrain_iters == 0 else train_config_from_args(args, args.pretrain_iters, options),
        options=options,
        pretrain_teacher=args.pretrain_teacher,
        data_root=args.data_root,
        resume=args.resume,
        view_features=args.view_features,
        object_features=args.object_features,
        text_encoder=args.text_encoder,
        train_on_val=args.train_on_val,
    )
    distill(plan, device=args.device, progress=not args.no_progress)
    return 0


def distill_options(args) -> dict:
    """The options given, recorded in distill_config.json: ``--train-config``'s recipe and the distillation flags."""
    from ..train.config import train_options

    options = dict(train_options(args.train_config))
    for flag, key in (
        ("alpha", "distill_alpha"),
        ("weighting", "ntd_weighting"),
        ("branches", "ntd_branches"),
        ("method", "distill_method"),
        ("teacher_cache", "teacher_cache"),
    ):
        if getattr(args, flag) is not None:
            options[key] = getattr(args, flag)
    if args.no_ntd:
        options["use_ntd"] = False
    if args.no_kl:
        options["use_kl"] = False
    return options
