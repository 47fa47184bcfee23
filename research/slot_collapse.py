"""Where the navigable query slots collapse: per NQG block, the slots' mean pairwise cosine before and after it, their
effective rank after it, and the mean norm of the residual stream entering the block against the block's update.

Usage: python research/slot_collapse.py CHECKPOINT [CHECKPOINT ...] --data-root ROOT [--episodes 16], e.g.
`src/qad/demo_weights/teacher --data-root ~/.cache/qad/world/small-seed0-v5` (the shipped demo teacher on the
small world's val_unseen). Greedy rollouts; the first decision step of each episode is read.
"""

import argparse

import torch

from qad.agent.rollout import rollout
from qad.env import NavEnv
from qad.eval.slots import slot_diversity
from qad.models import Navigator
from qad.train.data import load_data


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", help="checkpoint or run folders")
    parser.add_argument("--data-root", required=True, help="e.g. ~/.cache/qad/world/small-seed0-v5")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--episodes", type=int, default=16)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    data = load_data(args.data_root, "r2r", [args.split], progress=False)
    for ckpt in args.checkpoints:
        model = Navigator.from_pretrained(ckpt).eval()
        gen = model.interaction.generator
        seen = {}

        def hook(tag, seen=seen):
            def record(module, inputs, output):
                seen.setdefault(tag, (inputs[0].detach(), output[0].detach()))  # the first step only

            return record

        handles = [layer.register_forward_hook(hook(f"local {i}")) for i, layer in enumerate(gen.local_layers)]
        handles += [layer.register_forward_hook(hook(f"global {i}")) for i, layer in enumerate(gen.global_layers)]
        env = NavEnv(data.graphs, data.features, max_steps=15, objects=data.objects)
        with torch.no_grad():
            rollout(model, env, data.splits[args.split][: args.episodes], data.tokenizer, "argmax")
        slots = gen.local_queries.detach()
        print(f"{ckpt}: learned local slots: std {float(slots.std()):.3f}, norm {float(slots.norm(dim=-1).mean()):.2f}")
        for tag, (x, y) in seen.items():
            cos_in, _ = slot_diversity(x)
            cos_out, rank_out = slot_diversity(y)
            print(
                f"  NQG {tag}: cosine in {float(cos_in.mean()):.3f} -> out {float(cos_out.mean()):.3f}, "
                f"rank out {float(rank_out.mean()):.2f}; |slot in| {float(x.norm(dim=-1).mean()):.2f}, "
                f"|update| {float((y - x).norm(dim=-1).mean()):.2f}"
            )
        for handle in handles:
            handle.remove()


if __name__ == "__main__":
    main()
