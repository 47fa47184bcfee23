"""`qad train` (imitation/DAgger fine-tuning); `qad predict` is in ``predict.py``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import ConfigError
from ..train.config import TRAIN_PRESETS
from .common import (
    add_data_args,
    add_feature_args,
    add_run_args,
    nonnegative_int,
    positive_float,
    positive_int,
)

DEFAULT_MODEL = "teacher-small"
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


class _Given(argparse.Action):
    """Stores the value and notes that the flag was given (``<dest>_given``)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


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
        default=default_iters,
        action=_Given,
        help=f"training iterations (default {default_iters}, or the --train-config recipe's own)",
    )
    p.set_defaults(iters_given=False)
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


def check_train_flags(args, parser: argparse.ArgumentParser, single_run: bool = True) -> None:
    """Refuse flags that a run would ignore (before any data is read), then fill in the default model config.

    ``--resume`` continues with the run's saved configuration: any other flag given a value other than its
    default and other than the run saved (except ``RESUME_MAY_CHANGE``) is refused, all named in one line.
    ``--init`` brings its model config: ``--config`` beside it is refused. The model config and the training
    options are checked here too, and (``single_run``: RUN_DIR is one run, not distillation's two stages) that
    ``--resume`` names a run."""
    if args.resume:
        out = Path(args.out)
        if single_run and not (out / "train_config.json").is_file():
            raise ConfigError(f"--resume {args.out}: no train_config.json there (not a run to continue)")
        saved = _saved_run(out) if single_run else None
        given = given_flags(parser, args)
        changed = [
            action.option_strings[-1]
            for action in parser._actions
            if action.option_strings
            and action.dest not in RESUME_MAY_CHANGE | {"help"}
            and (
                action.dest in given
                if given is not None
                else getattr(args, action.dest, action.default) != action.default
            )
            and not (saved and _same_as_saved(args, action.dest, *saved))
        ]
        if changed:
            raise ConfigError(
                f"--resume continues {args.out} with its saved configuration: drop "
                f"{', '.join(changed)} (only --device and --no-progress may change)"
            )
    from ..train.config import train_options
    from ..train.runs import model_config

    if getattr(args, "init", None) and args.config is not None:
        differ = init_config_differences(args.init, model_config(args.config))
        if differ:
            raise ConfigError(
                f"--init {args.init} brings that run's model config, and --config {args.config} "
                f"differs from it ({', '.join(differ)}): drop --config"
            )
    if args.config is None and not args.resume and not getattr(args, "init", None):
        args.config = DEFAULT_MODEL

    for spec in (args.config, getattr(args, "student_config", None)):
        if spec is not None and not args.resume:
            model_config(spec)  # a bad preset name or config file fails here, before data is read
    if not args.resume:
        train_options(args.train_config)  # likewise the training options


def given_flags(parser: argparse.ArgumentParser, args) -> set[str] | None:
    """The destinations of the flags typed on the command line (``args.argv``, set by ``qad.cli.main``), a flag
    given its default value included; None when the command line is not known (a call from Python)."""
    argv = getattr(args, "argv", None)
    name = parser.prog.split()[-1]
    if argv is None or name not in argv:
        return None
    defaults = [(action, action.default) for action in parser._actions]
    for action, _ in defaults:
        action.default = argparse.SUPPRESS
    try:
        typed, _ = parser.parse_known_args(argv[argv.index(name) + 1 :], argparse.Namespace())
    finally:
        for action, default in defaults:
            action.default = default
    return set(vars(typed))


# Flags whose value a run saves in its train_config.json: on --resume, a flag equal to the saved value is no change.
SAVED_AS = {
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
}


def _saved_run(out: Path) -> tuple[dict, dict]:
    """A run's saved training options and its run.json (empty when absent)."""
    from ..paths import read_json

    info = read_json(out / "run.json") if (out / "run.json").is_file() else {}
    return read_json(out / "train_config.json"), info if isinstance(info, dict) else {}


def _same_as_saved(args, dest: str, saved: dict, info: dict) -> bool:
    value = getattr(args, dest)
    if dest in SAVED_AS:
        return isinstance(saved, dict) and saved.get(SAVED_AS[dest]) == value
    if dest == "time_budget":
        return isinstance(saved, dict) and saved.get("time_budget_s") == value * 60
    if dest == "config":
        return info.get("config") == value
    if dest == "data_root":
        return info.get("data_root") == str(Path(value).resolve())
    return False


def init_config_differences(init: str, named) -> list[str]:
    """The fields in which the model config ``named`` differs from the one the run ``init`` brings (the feature
    widths, which a new model takes from the data, and ``text_init`` aside)."""
    import dataclasses

    from ..models import NavigatorConfig
    from ..train.runs import checkpoint_dir

    brought = NavigatorConfig.from_json_file(checkpoint_dir(init) / "config.json")
    return [
        f.name
        for f in dataclasses.fields(brought)
        if f.name not in ("img_feat_dim", "obj_feat_dim", "text_init")
        and getattr(brought, f.name) != getattr(named, f.name)
    ]


def train_config_from_args(args, iters: int | None = None, options: dict | None = None):
    """The TrainConfig the flags give: ``options`` (default: ``--train-config``'s), the flags over them, the
    dataset's defaults for the rest. ``iters``: the stage's iterations (default ``--iters``; a recipe's own iters
    stand where ``--iters`` was left at its default)."""
    from ..train.config import make_train_config, parse_task_mix, train_options

    base = train_options(args.train_config) if options is None else dict(options)
    if base.get("dataset", args.dataset) != args.dataset:  # a recipe made for one dataset (the paper's)
        raise ConfigError(
            f"--train-config {args.train_config} is the {base['dataset']} recipe: pass --dataset {base['dataset']}"
        )
    iters = args.iters if iters is None else iters
    if "iters" in base and not getattr(args, "iters_given", True):
        iters = base["iters"]
    fields = dict(dataset=args.dataset, iters=iters, seed=args.seed)
    for flag, key in (
        ("batch_size", "batch_size"),
        ("lr", "lr"),
        ("val_every", "val_every"),
        ("val_max_episodes", "val_max_episodes"),
    ):
        if getattr(args, flag, None) is not None:
            fields[key] = getattr(args, flag)
    if getattr(args, "time_budget", None):
        fields["time_budget_s"] = args.time_budget * 60
    if getattr(args, "patience", None):
        fields["patience"] = args.patience
    if getattr(args, "fit_schedule", False):
        if not getattr(args, "time_budget", None):
            raise ConfigError("--fit-schedule fits the schedule to --time-budget: give both")
        fields["fit_schedule"] = True
    if getattr(args, "alg", None):
        fields["train_alg"] = args.alg
    if args.blind:
        fields["blind"] = True
    if getattr(args, "tasks", None):
        fields["pretrain_tasks"] = parse_task_mix(args.tasks)
    if getattr(args, "train_splits", None):
        from ..train.data import is_split_file

        fields["train_splits"] = [str(Path(s).resolve()) if is_split_file(s) else s for s in args.train_splits]
    cfg = make_train_config(base, "command line", **fields)
    check_splits(cfg, args)
    return cfg


def check_splits(cfg, args) -> None:
    """Validation splits have goals (split names, their predictions inside the run: TrainConfig's rule); no
    training split is named twice (a split and its file's path count as one); a validation split among the
    training splits only with --train-on-val (run.json then records it as a warning)."""
    from ..data.annotations import annotation_file, load_episodes, require_goals, split_problems
    from ..data.graph import GraphStore
    from .common import resolve_data_root

    root = resolve_data_root(getattr(args, "data_root", None))
    if cfg.val_every:  # a validation split without goals would be left out of every validation without a word
        graphs = GraphStore(root)
        for name in cfg.val_splits:
            episodes = load_episodes(root, cfg.dataset, name, graphs)
            require_goals(episodes, annotation_file(root, cfg.dataset, name), name, "validate the run")
    twice, on_val = split_problems(root, cfg.dataset, cfg.train_splits, cfg.val_splits)
    if twice:
        raise ConfigError(
            f"--train-splits names {', '.join(twice)} twice: each episode would be trained on twice as often; "
            "name each split once"
        )
    if on_val and not getattr(args, "train_on_val", False):
        raise ConfigError(
            f"--train-splits holds {', '.join(on_val)}, which chooses best/ and is reported as held out: drop "
            "it, or pass --train-on-val (run.json then records the warning)"
        )


def run_stage(args, stage: str = "train", step_factory=None, modules_fn=None) -> dict:
    """One training stage of the flags (``qad train``, ``qad pretrain``)."""
    from ..data.text import check_encoder_dir
    from ..train.runs import run

    if args.text_encoder:  # before the run folder is made: a folder transformers refuses is one line
        check_encoder_dir(args.text_encoder)
    return run(
        args.out,
        None if args.resume else train_config_from_args(args),
        args.config,
        args.data_root,
        init=args.init,
        resume=args.resume,
        view_features=args.view_features,
        object_features=args.object_features,
        text_encoder=args.text_encoder,
        device=args.device,
        progress=not args.no_progress,
        stage=stage,
        step_factory=step_factory,
        modules_fn=modules_fn,
    )


def run_train(args, parser: argparse.ArgumentParser | None = None) -> int:
    if parser is not None:
        check_train_flags(args, parser)
    run_stage(args, "train")
    return 0
