"""How much a built-in world's stop descriptions leave open: for each R2R episode of a split, the viewpoints
that fit its stop clause as well as the goal does (the same object within reach in the goal's room, a doorway of
the same room, the goal's room, the same part of the stairs), and the share of them within 3 m of the goal.
Its mean is the SR of an agent that reaches the right place perfectly and then picks among the fitting
viewpoints at random: a rough ceiling that the stop clauses alone put on a world.

Usage: python research/world_stop_ambiguity.py WORLD_ROOT [SPLIT]   (a `qad world build` root; default val_unseen)
"""
import argparse
import collections
import json
from pathlib import Path

import numpy as np

from qad.data.world.build import world_scenes
from qad.data.world.episodes import STOP_RANGE
from qad.data.world.layout import STAIRS
from qad.eval.metrics import SUCCESS_DISTANCE


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("world_root", help="a `qad world build` root, e.g. data/world-full")
    parser.add_argument("split", nargs="?", default="val_unseen", help="default val_unseen")
    args = parser.parse_args(argv)
    root, split = Path(args.world_root), args.split
    episodes = collections.defaultdict(list)
    for ep in json.loads((root / "R2R" / f"R2R_{split}.json").read_text()):
        episodes[ep["scan"]].append(ep)
    share, by_kind = [], collections.defaultdict(list)
    for _, scene in world_scenes(root):
        house, graph = scene.house, scene.graph
        if house.scan not in episodes:
            continue
        for ep in episodes[house.scan]:
            goal = graph.idx(ep["path"][-1])
            stop = scene._stop(goal)
            nodes = range(scene.n)
            if stop.kind == "stairs":
                fits = [v for v in nodes if scene.kind(v) == STAIRS and scene._stop(v).name == stop.name]
            elif stop.kind == "doorway":
                room = [r for r in house.rooms_of[goal] if house.rooms[r].kind == stop.room][0]
                fits = [v for v in nodes if len(house.rooms_of[v]) == 2 and room in house.rooms_of[v]]
            elif stop.kind == "object":
                fits = [v for v in nodes if house.region[v] == house.region[goal]
                        and any(house.things[o].name == stop.name for o in scene._salient(v, STOP_RANGE))]
            else:
                fits = [v for v in nodes if house.region[v] == house.region[goal]]
            within = float(np.mean([graph.dist[v, goal] < SUCCESS_DISTANCE for v in fits]))
            share.append(within)
            by_kind[stop.kind].append(within)
    print(f"{root} {split}: {len(share)} paths; mean share of fitting viewpoints within {SUCCESS_DISTANCE:g} m of the "
          f"goal {100 * np.mean(share):.1f}%")
    for kind, values in sorted(by_kind.items()):
        print(f"  {kind:8s} {len(values):4d} paths  {100 * np.mean(values):5.1f}%")


if __name__ == "__main__":
    main()
