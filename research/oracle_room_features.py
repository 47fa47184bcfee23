"""A diagnostic copy of a built-in world root whose view features know which room lies in each direction.

Part 2 of every view (``qad.data.feature_builder``: what lies that way along the graph) is replaced by, or
averaged with, the name embedding of the room type of the nearest viewpoint seen in that view (within 10 m):
an ideal "which room is that" recogniser, which the object-observation features only approximate (the room
probe, ``research/room_probe.py``). Training on the copy tells whether recognising rooms is what limits the agent.

Usage: python research/oracle_room_features.py WORLD_ROOT OUT_ROOT replace|add   (e.g. data/world-full
/tmp/exp/world-oracle replace)
(copies WORLD_ROOT to OUT_ROOT, writes OUT_ROOT/features/views.h5 and links the built objects.h5; 30 s)
"""
import argparse
import os
import shutil
from pathlib import Path

import numpy as np

from qad.data.feature_builder import feature_paths, name_embeddings
from qad.data.features import FeatureStore, feature_key, write_view_features
from qad.data.geometry import NUM_VIEWS, heading_elevation, view_index
from qad.data.world.build import world_scenes

SIGHT_M = 10.0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("world_root", help="a `qad world build` root with features, e.g. data/world-full")
    parser.add_argument("out_root", help="where the copy goes, e.g. /tmp/exp/world-oracle")
    parser.add_argument("mode", choices=("replace", "add"), help="replace part 2, or average it with the oracle")
    args = parser.parse_args(argv)
    src, dst, mode = Path(args.world_root), Path(args.out_root), args.mode
    if not dst.exists():
        shutil.copytree(src, dst)
    (dst / "features").mkdir(exist_ok=True)
    objects = dst / "features" / "objects.h5"
    if not objects.exists():
        os.symlink(feature_paths(src).objects.resolve(), objects)
    store = FeatureStore(feature_paths(src).views)
    out = {}
    for _split, scene in world_scenes(src):
        house, graph = scene.house, scene.graph
        if feature_key(house.scan, graph.viewpoints[0]) in out:
            continue
        kinds = [scene.kind(j) for j in range(len(graph))]
        table = dict(zip(sorted(set(kinds)), name_embeddings(sorted(set(kinds)))))
        width = next(iter(table.values())).shape[0]
        for i in range(len(graph)):
            feats = np.array(store.get(house.scan, graph.viewpoints[i]), dtype=np.float32)
            room_that_way = np.zeros((NUM_VIEWS, width), np.float32)
            nearest = np.full(NUM_VIEWS, SIGHT_M)
            seen = np.flatnonzero(graph.visible[i])
            if len(seen):
                delta = graph.positions[seen] - graph.positions[i]
                views = np.asarray(view_index(*heading_elevation(delta))).reshape(-1)
                for j, dist, v in zip(seen, np.linalg.norm(delta, axis=1), views):
                    if dist <= nearest[v]:
                        nearest[v] = dist
                        room_that_way[v] = table[kinds[j]]
            part2 = feats[:, width:]
            feats[:, width:] = room_that_way if mode == "replace" else 0.5 * part2 + 0.5 * room_that_way
            out[feature_key(house.scan, graph.viewpoints[i])] = feats
    write_view_features(dst / "features" / "views.h5", out, {"layout": f"oracle room features ({mode}), a diagnostic"})
    print(f"{len(out)} viewpoints -> {dst / 'features' / 'views.h5'}")


if __name__ == "__main__":
    main()
