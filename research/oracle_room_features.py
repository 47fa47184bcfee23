"""A diagnostic copy of a built-in world root whose view features know which room lies in each direction.

Part 2 of every view (``qad.data.feature_builder``: what lies that way along the graph) is replaced by, or
averaged with, the name embedding of the room type of the nearest viewpoint seen in that view (within 10 m):
an ideal "which room is that" recogniser, which the object-observation features only approximate (the room
probe, ``scripts/room_probe.py``). Training on the copy tells whether recognising rooms is what limits the agent.

Usage: python scripts/oracle_room_features.py WORLD_ROOT OUT_ROOT replace|add
(copies WORLD_ROOT to OUT_ROOT, writes OUT_ROOT/features/views.h5 and links the built objects.h5; 30 s)
"""
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from qad.data.feature_builder import feature_paths, name_embeddings
from qad.data.features import FeatureStore, feature_key, write_view_features
from qad.data.geometry import NUM_VIEWS, heading_elevation, view_index
from qad.data.world.build import world_scenes

SIGHT_M = 10.0

src, dst, mode = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
if mode not in ("replace", "add"):
    sys.exit(f"mode {mode!r}: replace or add")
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
