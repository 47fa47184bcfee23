"""Greedy rollouts of a run's best checkpoint with the action space cut to STOP and the current viewpoint's
neighbours (no jumps to far frontier nodes of the map): does the global branch cause the errors?

Usage: python research/local_only_eval.py RUN_DIR DATA_ROOT OUT.json [SPLIT]   (default val_unseen), e.g.
`runs/world-ema data/world-full local.json`

It replaces the private `_Track.step` of the rollout module for the whole process (no public hook exists
to cut the action space; see research/README.md): do not import it into other code.
Writes the predictions in the submission format; score them with `qad evaluate --preds OUT.json`.
"""
import argparse
import json

import torch

from qad.models import Navigator
try:   # qad.agent after the train/ split, train/rollout.py before it
    from qad.agent import rollout as rollout_module
except ImportError:
    from qad.train import rollout as rollout_module
try:   # train/data.py after the train/ split, trainer.py before it
    from qad.train.data import load_data
except ImportError:
    from qad.train.trainer import load_data
try:   # eval/rollouts.py after the train/ split, trainer.py before it
    from qad.eval.rollouts import evaluate_split
except ImportError:
    from qad.train.trainer import evaluate_split


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="run directory whose best/ is loaded, e.g. runs/world-ema")
    parser.add_argument("data_root", help="e.g. data/world-full")
    parser.add_argument("out", help="predictions file to write, e.g. local.json")
    parser.add_argument("split", nargs="?", default="val_unseen", help="default val_unseen")
    args = parser.parse_args(argv)
    run, root, out, split = args.run, args.data_root, args.out, args.split
    full_step = rollout_module._Track.step


    def local_step(self, obs, active, attentions=False):
        outputs, gb = full_step(self, obs, active, attentions)
        for b, rows in enumerate(gb.nodes):
            neighbours = set(self.pano.cand_nodes[b])
            far = [k + 1 for k, node in enumerate(rows) if node not in neighbours]
            outputs.fused_logits[b, far] = float("-inf")
        return outputs, gb


    rollout_module._Track.step = local_step
    data = load_data(root, "r2r", [split])
    model = Navigator.from_pretrained(f"{run}/best").eval()
    with torch.no_grad():
        summary, _, preds = evaluate_split(model, data, split)
    print({k: round(v, 2) for k, v in summary.items()})
    with open(out, "w") as fh:
        json.dump(preds, fh)


if __name__ == "__main__":
    main()
