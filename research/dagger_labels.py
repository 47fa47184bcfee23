"""What sampled (DAgger) rollouts of a trained run supervise: visited states, STOP labels, argmax-STOP
states, labels that are not a neighbour of the current node.

Usage: python research/dagger_labels.py [DATA_ROOT] --run RUN   (default data root data/world-full; the journal's
run: --run runs/world-full-teacher)
"""
import argparse
import collections

import torch

from qad.env import NavEnv
from qad.env.expert import ExpertPolicy
from qad.models import Navigator

try:   # qad.agent after the train/ split, train/rollout.py before it
    from qad.agent.rollout import IGNORE, rollout
except ImportError:
    from qad.train.rollout import IGNORE, rollout
try:   # train/data.py after the train/ split, trainer.py before it
    from qad.train.data import load_data
except ImportError:
    from qad.train.trainer import load_data


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data_root", nargs="?", default="data/world-full", help="default data/world-full")
    parser.add_argument("--run", required=True,
                        help="run directory whose best/ is loaded, e.g. runs/world-full-teacher")
    args = parser.parse_args(argv)
    root, run = args.data_root, args.run
    torch.manual_seed(0)
    data = load_data(root, "r2r", ["train"])
    model = Navigator.from_pretrained(f"{run}/best").eval()
    env = NavEnv(data.graphs, data.features, max_steps=15)
    episodes = data.splits["train"][:48]
    gen = torch.Generator().manual_seed(1)
    stats = collections.Counter()
    with torch.no_grad():
        for s in range(0, len(episodes), 16):
            res = rollout(model, env, episodes[s:s + 16], data.tokenizer, mode="sample", generator=gen,
                          expert=ExpertPolicy("spl"))
            for step in res.steps:
                for b, label in enumerate(step.labels.tolist()):
                    if not step.active[b]:
                        continue
                    stats["states"] += 1
                    stats["argmax_stop"] += int(step.outputs.fused_logits[b].argmax() == 0)
                    if label == IGNORE:
                        stats["unlabelled"] += 1
                    elif label == 0:
                        stats["stop_label"] += 1
                    else:
                        graph = data.graphs[episodes[s + b].scan]
                        stats["move_label"] += 1
                        chosen = step.nodes[b][label - 1]
                        stats["move_label_not_adjacent"] += int(chosen not in graph.adjacency[step.current[b]])
    print(dict(stats))


if __name__ == "__main__":
    main()
