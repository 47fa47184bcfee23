"""`qad train` (imitation/DAgger fine-tuning); `qad predict` is in ``predict.py``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import ConfigError
from ..train.config import TRAIN_PRESETS
from ..train.plan import DEFAULT_MODEL
from .common import (
    add_data_args,
    add_feature_args,
    add_run_args,
    nonnegative_int,
    positive_float,
    positive_int,
)

# What --resume may change: where the run goes on and what it shows, not what it trains (the feature-file flags
# may point a resumed run at its recorded files' new place).
RESUME_MAY_CHANGE = {
    "out",
    "resume",
    "device",
    "no_progress",
    "teacher",
    "pretrain_teacher",
    "view_features",
    "object_features",
}


def add_train_args(p: argparse.ArgumentParser, default_iters: int) -> None:
    """The flags of `qad train` (and of the commands that train as it does), in their help order."""
    add_data_args(p, split=None)
    add_feature_args(p, several=True)
    _add_episode_args(p)
    add_run_args(p)
    _add_model_args(p, default_iters)
    _add_recipe_args(p)


def _add_episode_args(p: argparse.ArgumentParser) -> None:
    """Which episodes train the model."""
    p.add_argument(
        "--train-splits",
        nargs="+",
        default=None,
        metavar="NAME|FILE",
        help="training episodes: splits of the dataset (R2R/R2R_<NAME>.json, ...) and/or annotation files "
        "in its release format, e.g. train prevalent_aug or train aug/my_paths.json (default: train)",
    )
    p.add_argument(
        "--train-on-val",
        action="store_true",
        help="allow --train-splits to hold a validation split (the one best/ is chosen on): recorded as a warning "
        "in run.json; refused without this flag",
    )


def _add_model_args(p: argparse.ArgumentParser, default_iters: int) -> None:
    """The model, its iterations, the run folder and where the weights start from."""
    p.add_argument(
        "--config",
        default=None,
        metavar="PRESET|FILE",
        help=f"model preset (listed by `qad models`) or a model config JSON (default {DEFAULT_MODEL}); "
        "with --init, only the config that run has",
    )
    p.add_argument(
        "--text-encoder",
        default=None,
        metavar="DIR",
        help="a local BERT-family checkpoint folder (config.json, weights, vocab) for the instruction "
        "encoder and tokenizer of a fresh model, recorded in its config (default: the packaged MiniLM)",
    )
    p.add_argument(
        "--iters",
        type=positive_int,
        default=None,
        help=f"training iterations (default {default_iters}, or the --train-config recipe's own)",
    )
    p.set_defaults(default_iters=default_iters)  # the command's, where neither --iters nor a recipe says
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (config, logs, checkpoints)")
    p.add_argument(
        "--init",
        metavar="RUN_DIR",
        help="start from this run's best/ (or last/) weights and model config (a --config beside it must be the same)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue RUN_DIR exactly where it stopped, with its saved configuration: no other flag "
        "but --device and --no-progress",
    )


def _add_recipe_args(p: argparse.ArgumentParser) -> None:
    """The training recipe and the flags over it: batch, learning rate, validation, budget, schedule."""
    p.add_argument("--batch-size", type=positive_int, default=None)
    p.add_argument("--lr", type=positive_float, default=None)
    p.add_argument("--val-every", type=nonnegative_int, default=None, help="validate every N iterations (0: never)")
    p.add_argument(
        "--val-max-episodes",
        type=positive_int,
        default=None,
        help="validate on N episodes of a split, evenly spaced over it (with the "
        'option "val_subset": "prefix", its first N)',
    )
    p.add_argument(
        "--train-config",
        metavar="PRESET|FILE",
        help=f"training options: a recipe ({', '.join(TRAIN_PRESETS)}; docs/results.md) or a JSON file "
        "of TrainConfig fields; the command-line flags override them",
    )
    p.add_argument("--blind", action="store_true", help="blank every instruction (instruction-blind control)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--time-budget",
        type=positive_float,
        default=None,
        metavar="MINUTES",
        help="stop after this many minutes of training (then validate and checkpoint)",
    )
    p.add_argument(
        "--patience",
        type=positive_int,
        default=None,
        metavar="N",
        help="stop at the plateau: once N validations in a row have not beaten best/ (--iters is then the most)",
    )
    p.add_argument(
        "--fit-schedule",
        action="store_true",
        help="with --time-budget: at every validation, refit the learning-rate schedule to the "
        "iterations the rest of the budget buys at the recent pace, so it decays to 0 as time "
        "runs out (--iters is then the most)",
    )


def register(sub) -> None:
    p = sub.add_parser(
        "train",
        help="fine-tune a navigator with imitation learning and DAgger",
        description="Fine-tune a navigator (teacher forcing x ml_weight plus DAgger rollouts "
        "supervised by the expert) with validation, best-checkpoint selection and exact resume.",
    )
    add_train_args(p, default_iters=2000)
    p.add_argument("--alg", choices=("dagger", "imitation"), default=None, help="training algorithm (default dagger)")
    p.set_defaults(func=lambda args: run_train(args, p))


def run_stage(args, parser: argparse.ArgumentParser | None, stage: str = "train", step_factory=None, modules_fn=None):
    """One training stage of the flags (``qad train``, ``qad pretrain``): its plan (``train_plan``), run."""
    from ..train.runs import run

    plan = train_plan(args, parser, stage)
    return run(
        plan,
        device=args.device,
        progress=not args.no_progress,
        step_factory=step_factory,
        modules_fn=modules_fn,
    )


def train_plan(args, parser: argparse.ArgumentParser | None = None, stage: str = "train"):
    """The run the flags name: on ``--resume`` the saved run's plan (``RunPlan.from_run``; the feature-file flags
    point it at its recorded files' new place), a flag that would change it refused (``check_resume_flags``);
    else a new run's plan (``plan_run``, which checks the model, the text encoder and the splits)."""
    from ..train.plan import FeatureFiles, RunPlan, plan_run

    if args.resume:
        plan = RunPlan.from_run(args.out, FeatureFiles.of(args.view_features, args.object_features), stage)
        check_resume_flags(args, parser, plan)
        return plan
    return plan_run(
        args.out,
        train_config_from_args(args),
        args.config,
        init=args.init,
        data_root=args.data_root,
        view_features=args.view_features,
        object_features=args.object_features,
        text_encoder=args.text_encoder,
        train_on_val=args.train_on_val,
        stage=stage,
    )


# The flags that set a field of a run's plan (a TrainConfig field, the model config run.json names, the data root):
# on --resume, such a flag given the saved run's value is no change.
PLAN_FIELDS = {
    "iters": "iters",
    "batch_size": "batch_size",
    "lr": "lr",
    "val_every": "val_every",
    "val_max_episodes": "val_max_episodes",
    "seed": "seed",
    "dataset": "dataset",
    "alg": "train_alg",
    "blind": "blind",
    "fit_schedule": "fit_schedule",
    "patience": "patience",
    "time_budget": "time_budget_s",
    "tasks": "pretrain_tasks",
    "train_splits": "train_splits",
    "config": "model",
    "data_root": "data_root",
}


def check_resume_flags(args, parser: argparse.ArgumentParser | None, saved=None) -> None:
    """``--resume`` continues a run with its saved configuration: a flag given (``given_flags``) that would change
    it is refused, all named in one line, before any data is read. ``saved``: the run's plan (``RunPlan``), against
    which a flag of ``PLAN_FIELDS`` given the saved value is no change; None (a distillation's two stages): every
    flag but ``RESUME_MAY_CHANGE`` is a change."""
    given = [dest for dest in given_flags(parser, args) if dest not in RESUME_MAY_CHANGE]
    if saved is not None:
        fields = _recipe_fields(args)
        asked = {PLAN_FIELDS[d]: fields.get(PLAN_FIELDS[d], getattr(args, d)) for d in given if d in PLAN_FIELDS}
        differ = set(saved.differences(asked))
        given = [d for d in given if d not in PLAN_FIELDS or PLAN_FIELDS[d] in differ]
    if given:
        raise ConfigError(
            f"--resume continues {args.out} with its saved configuration: drop "
            f"{', '.join('--' + d.replace('_', '-') for d in given)} (only --device and --no-progress may change)"
        )


def given_flags(parser: argparse.ArgumentParser | None, args) -> list[str]:
    """The destinations of the flags typed on the command line, in the parser's order: ``args.argv`` (set by
    ``qad.cli.main``) parsed again with nothing filled in for a flag not typed, so that a flag typed at its default
    value counts. Where the command line is not known (a call from Python), the flags whose value is not their
    default."""
    argv, command = getattr(args, "argv", None), getattr(args, "command", None)
    if parser is None:
        return []
    if argv is None or command not in argv:
        return [dest for dest, value in vars(args).items() if value != parser.get_default(dest)]
    unset = object()
    typed, _ = parser.parse_known_args(
        argv[argv.index(command) + 1 :], argparse.Namespace(**dict.fromkeys(vars(args), unset))
    )
    return [dest for dest, value in vars(typed).items() if value is not unset]


def train_config_from_args(args, iters: int | None = None, options: dict | None = None):
    """The TrainConfig the flags give: ``options`` (default: ``--train-config``'s), the flags over them, the
    dataset's defaults for the rest. ``iters``: the stage's iterations (default ``--iters``, else the recipe's own,
    else the command's default)."""
    from ..train.config import make_train_config, train_options

    base = train_options(args.train_config) if options is None else dict(options)
    if base.get("dataset", args.dataset) != args.dataset:  # a recipe made for one dataset (the paper's)
        raise ConfigError(
            f"--train-config {args.train_config} is the {base['dataset']} recipe: pass --dataset {base['dataset']}"
        )
    if getattr(args, "fit_schedule", False) and not getattr(args, "time_budget", None):
        raise ConfigError("--fit-schedule fits the schedule to --time-budget: give both")
    for given in (iters, args.iters, base.get("iters"), getattr(args, "default_iters", None)):
        if given is not None:
            iters = given
            break
    fields = dict(dataset=args.dataset, iters=iters, seed=args.seed, **_recipe_fields(args))
    return make_train_config(base, "command line", **fields)


def _recipe_fields(args) -> dict:
    """The TrainConfig fields that the recipe flags given set (their values as the config holds them)."""
    from ..train.config import parse_task_mix

    fields = {
        key: getattr(args, flag)
        for flag, key in (
            ("batch_size", "batch_size"),
            ("lr", "lr"),
            ("val_every", "val_every"),
            ("val_max_episodes", "val_max_episodes"),
            ("patience", "patience"),
            ("alg", "train_alg"),
        )
        if getattr(args, flag, None) is not None
    }
    if getattr(args, "time_budget", None):
        fields["time_budget_s"] = args.time_budget * 60
    if getattr(args, "fit_schedule", False):
        fields["fit_schedule"] = True
    if args.blind:
        fields["blind"] = True
    if getattr(args, "tasks", None):
        fields["pretrain_tasks"] = parse_task_mix(args.tasks)
    if getattr(args, "train_splits", None):
        from ..train.data import is_split_file

        fields["train_splits"] = [str(Path(s).resolve()) if is_split_file(s) else s for s in args.train_splits]
    return fields


def run_train(args, parser: argparse.ArgumentParser | None = None) -> int:
    run_stage(args, parser, "train")
    return 0
