"""Greedy rollouts of a run's best checkpoint with the action space cut to STOP and the current viewpoint's
neighbours (no jumps to far frontier nodes of the map): does the global branch cause the errors?

Usage: python scripts/local_only_eval.py RUN_DIR DATA_ROOT OUT.json [SPLIT]   (default val_unseen)
Writes the predictions in the submission format; score them with `qad evaluate --preds OUT.json`.
"""
import json
import sys

import torch

from qad.models import Navigator
from qad.train import rollout as rollout_module
from qad.train.trainer import evaluate_split, load_data

run, root, out = sys.argv[1:4]
split = sys.argv[4] if len(sys.argv) > 4 else "val_unseen"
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
