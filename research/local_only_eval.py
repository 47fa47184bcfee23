"""Greedy rollouts of a run's best checkpoint with the action space cut to STOP and the current viewpoint's
neighbours (no jumps to far frontier nodes of the map): does the global branch cause the errors?

Usage: python research/local_only_eval.py RUN_DIR DATA_ROOT OUT.json [SPLIT]   (default val_unseen), e.g.
`runs/world-ema data/world-full local.json`

It cuts the action space through the rollout's public logits hook (`qad.agent.rollout.LogitsHook`).
Writes the predictions in the submission format; score them with `qad evaluate --preds OUT.json`.
"""
import argparse
import json

import torch

from qad.eval.rollouts import evaluate_split
from qad.models import Navigator
from qad.train.data import load_data


def local_only(outputs, context):
    """Every map row but STOP and the current viewpoint's neighbours gets -inf."""
    for b, rows in enumerate(context.nodes):
        neighbours = set(context.candidates[b])
        far = [k + 1 for k, node in enumerate(rows) if node not in neighbours]
        outputs.fused_logits[b, far] = float("-inf")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="run directory whose best/ is loaded, e.g. runs/world-ema")
    parser.add_argument("data_root", help="e.g. data/world-full")
    parser.add_argument("out", help="predictions file to write, e.g. local.json")
    parser.add_argument("split", nargs="?", default="val_unseen", help="default val_unseen")
    args = parser.parse_args(argv)
    data = load_data(args.data_root, "r2r", [args.split])
    model = Navigator.from_pretrained(args.run).eval()
    with torch.no_grad():
        summary, _, preds = evaluate_split(model, data, args.split, logits_hook=local_only)
    print({k: round(v, 2) for k, v in summary.items()})
    with open(args.out, "w") as fh:
        json.dump(preds, fh)


if __name__ == "__main__":
    main()
