"""How well a built-in world's view features name rooms: linear probes (logistic regression, fitted on the
train houses, scored on the val_unseen houses).

1. a viewpoint's mean view feature -> the room type it stands in;
2. the view a candidate lies in -> the candidate's room type, over the moves that enter another room (what an
   agent reads when an instruction says "turn left into the kitchen" and it has not stepped in yet).

Usage: python research/room_probe.py WORLD_ROOT   (a `qad world build` root whose features are built, e.g.
data/world-full)
Prints each probe's accuracy beside the majority class, and the most frequent confusions of the second.
"""
import argparse
import collections
from pathlib import Path

import numpy as np
import torch

from qad.data.feature_builder import feature_paths
from qad.data.features import FeatureStore
from qad.data.world.build import world_scenes


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("world_root", help="a `qad world build` root with features, e.g. data/world-full")
    args = parser.parse_args(argv)
    root = Path(args.world_root)
    store = FeatureStore(feature_paths(root).views)
    node_x, node_y = collections.defaultdict(list), collections.defaultdict(list)
    move_x, move_y = collections.defaultdict(list), collections.defaultdict(list)
    for split, scene in world_scenes(root):
        if split not in ("train", "val_unseen"):
            continue
        house, graph = scene.house, scene.graph
        for i in range(len(graph)):
            feats = store.get(house.scan, graph.viewpoints[i])
            node_x[split].append(feats.mean(0))
            node_y[split].append(scene.kind(i))
            for cand in graph.candidates_idx(i):
                j = graph.index[cand.viewpoint]
                if scene.kind(j) != scene.kind(i):
                    move_x[split].append(feats[cand.view_index])
                    move_y[split].append(scene.kind(j))


    def probe(xs, ys, name, steps=300):
        kinds = sorted(set(ys["train"]) | set(ys["val_unseen"]))
        code = {k: i for i, k in enumerate(kinds)}
        x_tr, x_va = (torch.tensor(np.stack(xs[s]), dtype=torch.float32) for s in ("train", "val_unseen"))
        y_tr, y_va = (torch.tensor([code[k] for k in ys[s]]) for s in ("train", "val_unseen"))
        mean, std = x_tr.mean(0), x_tr.std(0) + 1e-6
        x_tr, x_va = (x_tr - mean) / std, (x_va - mean) / std
        torch.manual_seed(0)
        linear = torch.nn.Linear(x_tr.shape[1], len(kinds))
        opt = torch.optim.Adam(linear.parameters(), lr=1e-2, weight_decay=1e-4)
        for _ in range(steps):
            opt.zero_grad()
            torch.nn.functional.cross_entropy(linear(x_tr), y_tr).backward()
            opt.step()
        with torch.no_grad():
            pred_tr, pred_va = linear(x_tr).argmax(-1), linear(x_va).argmax(-1)
        majority = float((y_va == torch.bincount(y_tr).argmax()).float().mean())
        print(f"{name}: {len(kinds)} room types; train {len(y_tr)} acc {float((pred_tr == y_tr).float().mean()):.3f}; "
              f"val_unseen {len(y_va)} acc {float((pred_va == y_va).float().mean()):.3f} "
              f"(majority class {majority:.3f})")
        return [(kinds[a], kinds[b]) for a, b in zip(y_va.tolist(), pred_va.tolist()) if a != b]


    probe(node_x, node_y, "viewpoint's mean view feature -> its room type")
    errors = probe(move_x, move_y, "candidate's view -> the candidate's room type (moves into another room)")
    print("most frequent confusions (true, predicted):", collections.Counter(errors).most_common(6))


if __name__ == "__main__":
    main()
