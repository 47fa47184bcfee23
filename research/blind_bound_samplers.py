"""The map-aware blind bound of the built-in world's R2R goal samplers, versions 2 and 3 against the current
one, on the same houses.

The bound of a start is the success of the best single stop for an agent that knows the house and the
sampler's goal distribution from that start, but not the instruction (`Scene.blind_bounds`); a sampler's
bound is its mean over the starts the sampler draws from (uniformly). Version 2 drew any viewpoint as the
start and its goal (4-6 edges, 5-20 m) with every room equally likely (a quarter in the start's room);
the current sampler (`Scene.goal_weights`, `Scene.r2r_starts`) is described in `qad.data.world.episodes`.

Usage: python research/blind_bound_samplers.py WORLD_ROOT [SPLIT_GROUP]   (train, val_unseen or test; default
val_unseen; a `qad world build` root: its houses are regenerated from the manifest), e.g. data/world-full
"""
import argparse

import numpy as np

from qad.data.world.build import world_scenes
from qad.data.world.episodes import GOAL_GAME_ROUNDS, R2R_HOPS, R2R_METRES, START_ROOM_WEIGHT, SUCCESS_M

VERSION2_HOPS = (4, 6)


def version2_bounds(scene) -> np.ndarray:
    ok = scene.eligible(VERSION2_HOPS, R2R_METRES)
    near = scene.graph.dist < SUCCESS_M
    region = scene.house.region
    out = []
    for s in range(scene.n):
        goals = np.flatnonzero(ok[s])
        if not len(goals):
            continue
        rooms = region[goals]
        size = np.array([(rooms == r).sum() for r in rooms])
        w = np.where(rooms == region[s], START_ROOM_WEIGHT, 1.0) / size
        out.append(float((near[:, goals] @ (w / w.sum())).max()))
    return np.array(out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("world_root", help="a `qad world build` root, e.g. data/world-full")
    parser.add_argument("split_group", nargs="?", default="val_unseen", choices=("train", "val_unseen", "test"),
                        help="the houses of this split group (default val_unseen)")
    args = parser.parse_args(argv)
    group = args.split_group
    old, v3, new = [], [], []
    spread = {1: [], GOAL_GAME_ROUNDS: []}   # effective number of goals (exp of the entropy) over eligible goals
    for g, scene in world_scenes(args.world_root):
        if g != group:
            continue
        old.append(version2_bounds(scene).mean())
        ok = scene.eligible(R2R_HOPS, R2R_METRES)
        for out, rounds in ((v3, 1), (new, GOAL_GAME_ROUNDS)):
            dists = scene.goal_distributions(ok, rounds)
            bounds = scene.blind_bounds(ok, dists)
            starts = scene.r2r_starts(bounds)
            out.append(bounds[starts].mean())
            spread[rounds] += [np.exp(-(p * np.log(p)).sum()) / len(p) for p in (dists[s][1] for s in starts)]
    print(f"{group}: {len(old)} houses; blind bound (SR %, mean over houses) version 2 sampler "
          f"{100 * np.mean(old):.1f}, version 3 {100 * np.mean(v3):.1f}, current sampler {100 * np.mean(new):.1f}; "
          f"effective goals per start (share of the eligible ones) version 3 {np.mean(spread[1]):.2f}, "
          f"current {np.mean(spread[GOAL_GAME_ROUNDS]):.2f}")


if __name__ == "__main__":
    main()
