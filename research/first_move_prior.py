"""How often a blind rule picks the reference path's first move: go to the neighbour of the start whose mean
graph distance to the rest of the house is smallest ("towards the middle of the house").

Usage: python research/first_move_prior.py DATA_ROOT [SPLIT]   (default val_unseen; R2R annotations), e.g.
data/world-full or ../shared/data
Prints the start's mean degree, the chance of a uniformly random first move, and the rule's agreement.
"""
import argparse

import numpy as np

from qad.data.annotations import load_episodes
from qad.data.graph import GraphStore


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data_root", help="a data root with R2R annotations, e.g. data/world-full or ../shared/data")
    parser.add_argument("split", nargs="?", default="val_unseen", help="default val_unseen")
    args = parser.parse_args(argv)
    root, split = args.data_root, args.split
    graphs = GraphStore(root)
    degree, chance, rule = [], [], []
    for ep in load_episodes(root, "r2r", split, graphs):
        if len(ep.path) < 2:
            continue
        graph = graphs[ep.scan]
        neighbours = graph.neighbors(ep.start)
        degree.append(len(neighbours))
        chance.append(1.0 / len(neighbours))
        rule.append(min(neighbours, key=lambda vp: graph.dist[graph.idx(vp)].mean()) == ep.path[1])
    print(f"{root} {split}: {len(rule)} episodes, start degree {np.mean(degree):.2f}, random first move "
          f"{100 * np.mean(chance):.1f}%, towards-the-middle rule {100 * np.mean(rule):.1f}%")


if __name__ == "__main__":
    main()
