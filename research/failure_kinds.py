"""Where an agent's R2R-format predictions go wrong, beyond `qad evaluate`'s outcome table.

1. SR by instruction length (word-count quartiles), by reference path length, and for the shortest against
   the longest instruction of each path (the same route, described with more or less detail): an agent that
   follows instructions step by step should gain from detail, one that heads for the named goal should not.
2. The first move off the reference path: a tie (the chosen node is within 0.5 m as close to the goal as the
   reference's next node), a move away, or a stop before the end; with the SR of each group.
3. Built-in world version 1 roots only: the turn word of each room entry. World version 1 named an entry's
   turn by the larger of the turn made to step in and the turn made right after it, so "enter the hall on your
   left" could mean "step into the hall, then turn left"; the departure rate at entries whose word differs
   from the stepping-in turn against the others. (Version 2 names every entry by its step-in turn.)

Usage: python research/failure_kinds.py DATA_ROOT PREDS.json [SPLIT]   (default val_unseen), e.g.
`data/world-full world-ema.json`
"""
import argparse
import collections
import json
from pathlib import Path

import numpy as np

from qad.data.graph import load_graph
from qad.eval.metrics import SUCCESS_DISTANCE


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data_root", help="a data root with R2R annotations, e.g. data/world-full or ../shared/data")
    parser.add_argument("preds", help="predictions in the R2R submission format (qad predict's output)")
    parser.add_argument("split", nargs="?", default="val_unseen", help="default val_unseen")
    args = parser.parse_args(argv)
    root, preds_file, split = Path(args.data_root), args.preds, args.split
    episodes = {}
    for ep in json.loads((root / "R2R" / f"R2R_{split}.json").read_text()):
        for i, text in enumerate(ep["instructions"]):
            episodes[f"{ep['path_id']}_{i}"] = (ep, text)
    graphs = {}

    def graph(scan):
        if scan not in graphs:
            graphs[scan] = load_graph(root / "connectivity" / f"{scan}_connectivity.json", cache=None)
        return graphs[scan]

    rows = _episode_rows(episodes, json.loads(Path(preds_file).read_text()), graph)
    print(f"{preds_file} on {root} {split}: {len(rows)} episodes, SR {100 * np.mean([r[3] for r in rows]):.2f}")
    _print_success_rates(rows, episodes)
    if (root / "WORLD.json").exists() and json.loads((root / "WORLD.json").read_text())["version"] == 1:
        _print_room_entries(root, rows, episodes, graph)


def _episode_rows(episodes, preds, graph):
    """(instr_id, words, path nodes, success, first departure kind, walk as node indices) per prediction."""
    rows = []
    for pred in preds:
        ep, text = episodes[pred["instr_id"]]
        g = graph(ep["scan"])
        path = [g.idx(v) for v in ep["path"]]
        walk = [g.idx(step[0]) for step in pred["trajectory"]]
        walk = [walk[0]] + [b for a, b in zip(walk, walk[1:]) if a != b]
        goal = path[-1]
        t = next((i for i in range(1, len(path)) if len(walk) <= i or walk[i] != path[i]), None)
        if t is None:
            kind = "no departure"
        elif len(walk) <= t:
            kind = "stopped early"
        else:
            kind = "tie" if g.dist[walk[t], goal] - g.dist[path[t], goal] < 0.5 else "away"
        rows.append((pred["instr_id"], len(text.split()), len(path), g.dist[walk[-1], goal] < SUCCESS_DISTANCE, kind,
                     walk))
    return rows


def _print_success_rates(rows, episodes):
    """Part 1 and 2: SR by instruction length, by path length, and by the first move off the path."""
    words = np.array([r[1] for r in rows])
    success = np.array([r[3] for r in rows])
    nodes = np.array([r[2] for r in rows])
    edges = np.quantile(words, [0, 0.25, 0.5, 0.75, 1.0])
    print("SR by instruction length:")
    for q, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        sel = (words >= lo) & ((words < hi) if q < 3 else (words <= hi))
        print(f"  {lo:3.0f}-{hi:3.0f} words: {sel.sum():5d} episodes, SR {100 * success[sel].mean():5.1f}")
    by_path = collections.defaultdict(list)   # the same path, its instructions from shortest to longest
    for r in rows:
        by_path[episodes[r[0]][0]["path_id"]].append((r[1], r[3]))
    triples = [sorted(v) for v in by_path.values() if len(v) >= 2]
    print(f"the same path ({len(triples)} paths): "
          f"SR of its shortest instruction {100 * np.mean([v[0][1] for v in triples]):.1f}, "
          f"of its longest {100 * np.mean([v[-1][1] for v in triples]):.1f} "
          f"({np.mean([v[-1][0] / v[0][0] for v in triples]):.2f}x the words)")
    print("SR by reference path length:")
    for n in sorted(set(nodes.tolist())):
        sel = nodes == n
        print(f"  {n} nodes: {sel.sum():5d} episodes, SR {100 * success[sel].mean():5.1f}")
    print("first move off the reference path:")
    for kind in ("no departure", "tie", "away", "stopped early"):
        sel = np.array([r[4] == kind for r in rows])
        sr = 100 * success[sel].mean() if sel.any() else 0
        print(f"  {kind:13s} {100 * sel.mean():5.1f}% of episodes, SR {sr:5.1f}")


def _print_room_entries(root, rows, episodes, graph):
    """Part 3 (world version 1 roots): the departure rate at room entries named by the turn after them."""
    from qad.data.geometry import heading_elevation, wrap_angle
    from qad.data.world.build import read_manifest, world_houses
    from qad.data.world.language import turn_word

    manifest = read_manifest(root)
    by_scan = collections.defaultdict(list)
    for r in rows:
        by_scan[episodes[r[0]][0]["scan"]].append(r)
    entries = collections.Counter()
    departures = collections.defaultdict(lambda: [0, 0])   # decision kind -> [left the path, reached]
    for _, house in world_houses(manifest["seed"], manifest["size"]):
        for instr_id, *_, walk in by_scan.get(house.scan, []):
            g = graph(house.scan)
            path = [g.idx(v) for v in episodes[instr_id][0]["path"]]
            h = heading_elevation(house.pos[path[1:]] - house.pos[path[:-1]])[0]
            turns = [None] + [float(wrap_angle(h[k] - h[k - 1])) for k in range(1, len(h))]   # turn at path[k]
            decision = {}   # decision t (the move path[t-1] -> path[t]) -> kind
            for k in range(2, len(path)):
                if house.region[path[k]] == house.region[path[k - 1]]:
                    continue
                options = [(abs(turns[p]), p) for p in (k - 1, k) if p < len(h)]
                p = max(options)[1]
                later = p == k and turn_word(turns[k]) != turn_word(turns[k - 1])
                decision[k] = "entry named by the turn after it" if later else "entry named by its own turn"
                entries[decision[k]] += 1
            for t in range(1, len(path)):
                if len(walk) < t or walk[:t] != path[:t]:
                    break
                counts = departures[decision.get(t, "other decisions")]
                counts[0] += len(walk) <= t or walk[t] != path[t]
                counts[1] += 1
    total = sum(entries.values())
    print(f"room entries after the first move: {total} (over the episodes' paths)")
    for kind, (left, reached) in sorted(departures.items()):
        share = f"{100 * entries[kind] / total:4.1f}% of entries, " if kind in entries else ""
        print(f"  {kind:34s} {share}left the path at {100 * left / reached:5.1f}% of {reached} decisions")


if __name__ == "__main__":
    main()
