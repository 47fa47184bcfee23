"""How far a built-in world route's description pins down its goal: the SR of an agent that understands the
description perfectly and has nothing else to go on.

For each R2R path of a split, every R2R-sized shortest path from the same start (R2R_HOPS edges, 5-20 m, as the
generator samples them) whose description equals the reference's is a path such an agent cannot tell from it;
it picks one of them, so its SR on the episode is the share of them that end within 3 m of the goal. The
description compared is what the generator writes the instructions from (`Scene.route`): the start turn, the
rooms entered in order with their entry turns, inner turns and stairs, and the stop; then again with the
landmarks passed in each room too. Instructions need not say all of it, so this is a ceiling on what they tell,
not a floor.

Usage: python research/route_ambiguity.py WORLD_ROOT [SPLIT]   (default val_unseen; a `qad world build` root)
"""
import argparse
import collections
import json
from pathlib import Path

import numpy as np

from qad.data.world.build import world_scenes
from qad.data.world.episodes import R2R_HOPS, R2R_METRES
from qad.eval.metrics import SUCCESS_DISTANCE


def description(route, landmarks: bool) -> tuple:
    legs = tuple((leg.room, leg.enter_turn, leg.turn, leg.stairs) + ((tuple(leg.landmarks),) if landmarks else ())
                 for leg in route.legs)
    return route.orient, legs, (route.stop.kind, route.stop.room, route.stop.name)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("world_root", help="a `qad world build` root, e.g. data/world-full")
    parser.add_argument("split", nargs="?", default="val_unseen", help="default val_unseen")
    args = parser.parse_args(argv)
    root, split = Path(args.world_root), args.split
    by_scan = collections.defaultdict(list)
    for ep in json.loads((root / "R2R" / f"R2R_{split}.json").read_text()):
        by_scan[ep["scan"]].append(ep)
    scores = {False: [], True: []}
    matches = {False: [], True: []}
    for _, scene in world_scenes(root):
        graph = scene.graph
        ok = scene.eligible(R2R_HOPS, R2R_METRES)
        for ep in by_scan.get(scene.house.scan, []):
            path = [graph.idx(v) for v in ep["path"]]
            start, goal = path[0], path[-1]
            routes = {g: scene.route(graph.path_idx(start, g), ep["heading"])
                      for g in np.flatnonzero(ok[start]).tolist()}
            reference = scene.route(path, ep["heading"])
            for landmarks in (False, True):
                want = description(reference, landmarks)
                same = [g for g, r in routes.items() if description(r, landmarks) == want] or [goal]
                scores[landmarks].append(np.mean([graph.dist[g, goal] <= SUCCESS_DISTANCE for g in same]))
                matches[landmarks].append(len(same))
    n = len(scores[False])
    print(f"{root} {split}: {n} paths")
    for landmarks in (False, True):
        what = "rooms, turns, stairs, stop and landmarks" if landmarks else "rooms, turns, stairs and stop"
        print(f"  description = {what}: SR ceiling {100 * np.mean(scores[landmarks]):.1f}; paths alike per reference: "
              f"mean {np.mean(matches[landmarks]):.2f}, "
              f"only itself {100 * np.mean(np.array(matches[landmarks]) == 1):.1f}%")


if __name__ == "__main__":
    main()
