"""`qad train` (imitation/DAgger fine-tuning) and `qad predict` (submission files from a run)."""

from __future__ import annotations

import argparse

from ..train.config import TRAIN_PRESETS
from .common import add_data_args, add_feature_args, add_run_args


def add_train_args(p: argparse.ArgumentParser, default_iters: int) -> None:
    add_data_args(p, split=None)
    add_feature_args(p)
    p.add_argument("--train-splits", nargs="+", default=None, metavar="NAME|FILE",
                   help="training episodes: splits of the dataset (R2R/R2R_<NAME>.json, ...) and/or annotation files "
                   "in its release format, e.g. train prevalent_aug or train aug/my_paths.json (default: train)")
    add_run_args(p)
    p.add_argument("--config", default="teacher-small", metavar="PRESET|FILE",
                   help="model preset (see `qad models`) or a model config JSON (default teacher-small)")
    p.add_argument("--iters", type=int, default=default_iters, help=f"training iterations (default {default_iters})")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (config, logs, checkpoints)")
    p.add_argument("--init", metavar="RUN_DIR", help="start from this run's best/ (or last/) weights")
    p.add_argument("--resume", action="store_true", help="continue RUN_DIR exactly where it stopped")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--val-every", type=int, default=None, help="validate every N iterations")
    p.add_argument("--val-max-episodes", type=int, default=None, help="validate on N episodes of a split, evenly spaced over it (with the "
                        "option \"val_subset\": \"prefix\", its first N)")
    p.add_argument("--train-config", metavar="PRESET|FILE",
                   help=f"training options: a recipe ({', '.join(TRAIN_PRESETS)}; docs/results.md) or a JSON file "
                        "of TrainConfig fields; the command-line flags override them")
    p.add_argument("--blind", action="store_true", help="blank every instruction (instruction-blind control)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                   help="stop after this many minutes of training (then validate and checkpoint)")
    p.add_argument("--fit-schedule", action="store_true",
                   help="with --time-budget: at every validation, refit the learning-rate schedule to the "
                        "iterations the rest of the budget buys at the recent pace, so it decays to 0 as time "
                        "runs out (--iters is then the most)")


def register(sub) -> None:
    p = sub.add_parser("train", help="fine-tune a navigator with imitation learning and DAgger",
                       description="Fine-tune a navigator (teacher forcing x ml_weight plus DAgger rollouts "
                       "supervised by the expert) with validation, best-checkpoint selection and exact resume.")
    add_train_args(p, default_iters=2000)
    p.add_argument("--alg", choices=("dagger", "imitation"), default=None, help="training algorithm (default dagger)")
    p.set_defaults(func=run_train)

    q = sub.add_parser("predict", help="write submission-format predictions of a trained run",
                       description="Greedy rollouts of RUN_DIR/best (or last) on a split, in the submission "
                       "format that `qad evaluate` scores.")
    q.add_argument("--run", required=True, metavar="RUN_DIR")
    add_data_args(q, split="val_unseen", dataset=False)
    add_feature_args(q)
    q.add_argument("--out", required=True, metavar="FILE")
    q.add_argument("--checkpoint", default="best", help="checkpoint folder inside the run (default best)")
    q.add_argument("--device", default="cpu")
    q.add_argument("--sample", type=int, default=None, metavar="N",
                   help="only N episodes of the split, drawn at random with --seed (score them with "
                   "`qad evaluate --only-present`)")
    q.add_argument("--seed", type=int, default=0, help="seed of --sample (default 0)")
    q.add_argument("--onnx", default=None, metavar="EXPORT_DIR",
                   help="drive the agent with an ONNX export of the run (`qad export onnx`, FP32 or --int8) in "
                   "onnxruntime instead of the PyTorch checkpoint")
    q.set_defaults(func=run_predict)


def run_train(args) -> int:
    from ..train.runs import train_from_args

    train_from_args(args, stage="train")
    return 0


def run_predict(args) -> int:
    from ..train.runs import predict_from_args

    return predict_from_args(args)
