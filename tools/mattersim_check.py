"""Compare qad's `MatterSim` package with the real Matterport3D Simulator (built by tools/build_mattersim.sh).

    python tools/mattersim_check.py --data ../shared/data            # every included viewpoint of every scan
    python tools/mattersim_check.py --data ../shared/data --scans 17DRP5sb8fy,8194nk5LbLH --fixture out.jsonl.gz

The real module runs in a subprocess (the system python3 it was built for, ``record`` below), which walks a fixed
protocol over each scan and writes every call it made and the state it got back, one JSON line per episode. This
process replays each line's calls on qad's module and compares: ids, ``ix``, order, ``step`` and ``viewIndex``
exactly; positions and angles as the largest absolute difference. Protocol, per included viewpoint:

- ``disc``: discretised views (DUET, HAMT, ...), vfov 60 degrees, 640x480: starts at 4 headings x 3 elevations;
  from each, every navigable location (action k, no turn) and the four camera turns, each a new episode + action;
- ``cont``: continuous angles, default camera (vfov 0.8, 320x240): the same starts and moves, turns of +-0.4 rad
  heading and +-0.25 rad elevation, and a start above the elevation limit;
  both with three more starts: headings -0.7 and 7.5 (wrapped) and pi/12 (a tie of the 30-degree rounding);
- ``free``: ``setRestrictedNavigation(False)``: one start, every neighbour in any direction, each move;
- ``duet``: DUET's ``make_candidate`` loop (newEpisode at view 0, then makeAction([0], [1.0], [0 or 1.0]) through
  the 36 views) with the candidate list it derives (first view seen, replaced by a closer one);
- ``batch``: batches of 4 viewpoints at once (newEpisode, then one action each).

``record`` must not import qad or anything beyond numpy (it runs on the system python next to the real .so).
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

HEADINGS = [0.0, 1.3, 3.2, 5.1]
ELEVATIONS = [-0.45, 0.0, 0.35]
CONT_TURNS = [(0.4, 0.0), (-0.4, 0.0), (0.0, 0.25), (0.0, -0.25)]
DISC_TURNS = [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)]
MODES = ("disc", "cont", "free", "duet", "batch")


# ---------------------------------------------------------------- both sides: drive a simulator, read its state


def new_sim(ms, connectivity: str, mode: str, batch: int = 1):
    sim = ms.Simulator()
    sim.setNavGraphPath(connectivity)
    sim.setRenderingEnabled(False)
    if mode in ("disc", "duet", "batch"):
        sim.setDiscretizedViewingAngles(True)
        sim.setCameraResolution(640, 480)
        sim.setCameraVFOV(math.radians(60))
    if mode == "free":
        sim.setRestrictedNavigation(False)
    sim.setBatchSize(batch)
    sim.initialize()
    return sim


def loc_rec(v) -> list:
    return [v.viewpointId, v.ix, v.x, v.y, v.z, v.rel_heading, v.rel_elevation, v.rel_distance]


def state_rec(s) -> list:
    return [s.scanId, s.step, s.heading, s.elevation, s.viewIndex, loc_rec(s.location),
            [loc_rec(v) for v in s.navigableLocations]]  # fmt: skip


def run_calls(sim, calls: list) -> list:
    """Play ``[["new", scans, vps, headings, elevations] | ["act", index, headings, elevations], ...]``; the states
    after the last call."""
    for call in calls:
        if call[0] == "new":
            sim.newEpisode(call[1], call[2], call[3], call[4])
        else:
            sim.makeAction(call[1], call[2], call[3])
    return [state_rec(s) for s in sim.getState()]


def duet_candidates(sim, scan: str, vp: str) -> tuple[list, list]:
    """DUET's make_candidate (map_nav_src/r2r/env.py) loop: the 36 states and the candidates it derives, each
    ``[viewpointId, pointId, idx, normalized_heading, normalized_elevation, distance, x, y, z]``."""
    states: list = []
    adj: dict = {}
    for ix in range(36):
        if ix == 0:
            sim.newEpisode([scan], [vp], [0], [math.radians(-30)])
        elif ix % 12 == 0:
            sim.makeAction([0], [1.0], [1.0])
        else:
            sim.makeAction([0], [1.0], [0])
        state = sim.getState()[0]
        states.append(state_rec(state))
        for j, loc in enumerate(state.navigableLocations[1:]):
            distance = math.sqrt(loc.rel_heading**2 + loc.rel_elevation**2)
            if loc.viewpointId not in adj or distance < adj[loc.viewpointId][5]:
                adj[loc.viewpointId] = [loc.viewpointId, ix, j + 1, state.heading + loc.rel_heading,
                                        state.elevation + loc.rel_elevation, distance, loc.x, loc.y, loc.z]  # fmt: skip
    return states, list(adj.values())


# ---------------------------------------------------------------- the real side: walk the protocol, write JSON lines


def included_viewpoints(connectivity: str, scan: str) -> list[str]:
    with open(os.path.join(connectivity, f"{scan}_connectivity.json")) as f:
        return [r["image_id"] for r in json.load(f) if r["included"]]


def record_scan(ms, sims: dict, connectivity: str, scan: str, light: bool = False):
    """Yield the protocol's records for one scan (``light``: fewer starts, for the test fixture)."""
    vps = included_viewpoints(connectivity, scan)
    headings = HEADINGS[1:3] if light else HEADINGS
    elevations = ELEVATIONS[:2] if light else ELEVATIONS
    for mode in ("disc", "cont"):
        sim, turns = sims[mode], DISC_TURNS if mode == "disc" else CONT_TURNS
        starts = [(h, e) for h in headings for e in elevations]
        if not light:  # wrap-around headings, a tie of the 30-degree rounding, an elevation over the limit
            starts += [(-0.7, 0.0), (7.5, -0.1), (math.pi / 12, 0.0)] + ([(2.0, 1.2)] if mode == "cont" else [])
        for vp in vps:
            for h, e in starts:
                start = ["new", [scan], [vp], [h], [e]]
                first = run_calls(sim, [start])
                yield {"mode": mode, "calls": [start], "states": first}
                n = len(first[0][6])
                actions = [(k, 0.0, 0.0) for k in range(n)] + [(0, dh, de) for dh, de in turns]
                for k, dh, de in actions:
                    calls = [start, ["act", [k], [dh], [de]]]
                    yield {"mode": mode, "calls": calls, "states": run_calls(sim, calls)}
    sim = sims["free"]
    for vp in vps:
        start = ["new", [scan], [vp], [0.9], [0.0]]
        first = run_calls(sim, [start])
        yield {"mode": "free", "calls": [start], "states": first}
        for k in range(1, len(first[0][6])):
            calls = [start, ["act", [k], [0.0], [0.0]]]
            yield {"mode": "free", "calls": calls, "states": run_calls(sim, calls)}
    for vp in vps:
        states, cands = duet_candidates(sims["duet"], scan, vp)
        yield {"mode": "duet", "scan": scan, "viewpoint": vp, "states": states, "candidates": cands}
    sim = sims["batch"]
    for g in range(0, len(vps) - 3, 4):
        group = vps[g : g + 4]
        start = ["new", [scan] * 4, group, [0.5 * k for k in range(4)], [-0.6, 0.0, 0.6, 0.1]]
        first = run_calls(sim, [start])
        act = ["act", [min(1, len(s[6]) - 1) for s in first], [1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]]
        yield {"mode": "batch", "calls": [start, act], "states": run_calls(sim, [start, act])}


def record(args) -> int:
    import MatterSim as ms

    if not str(getattr(ms, "__file__", "")).endswith(".so"):
        print(f"record: `import MatterSim` gave {ms.__file__}, not the real simulator's .so", file=sys.stderr)
        return 2
    sims = {m: new_sim(ms, args.connectivity, m, 4 if m == "batch" else 1) for m in MODES}
    out = (
        gzip.open(args.out, "wt")
        if args.out and args.out.endswith(".gz")
        else (open(args.out, "w") if args.out else sys.stdout)
    )
    for scan in args.scans.split(","):
        for rec in record_scan(ms, sims, args.connectivity, scan, light=args.light):
            rec.setdefault("scan", scan)
            out.write(json.dumps(rec, separators=(",", ":")) + "\n")
    out.close()
    return 0


# ---------------------------------------------------------------- this side: replay on qad's module, compare

FIELDS = ["x", "y", "z", "rel_heading", "rel_elevation", "rel_distance"]


class Tally:
    """Counts and largest differences of a comparison."""

    def __init__(self):
        self.records = self.states = self.locations = self.candidates = 0
        self.mismatches: list[str] = []  # exact-field differences (ids, order, ix, step, viewIndex, errors)
        self.max_diff = {f: 0.0 for f in ["heading", "elevation", *FIELDS, "cand_heading", "cand_elevation",
                                          "cand_distance"]}  # fmt: skip
        self.scans: set[str] = set()
        self.viewpoints: set[tuple[str, str]] = set()
        self.by_mode: dict[str, int] = {}

    def diff(self, name: str, a: float, b: float):
        d = abs(a - b)
        if not d <= self.max_diff[name]:
            self.max_diff[name] = d if d == d else math.inf

    def miss(self, where: str, what: str):
        if len(self.mismatches) < 50:
            self.mismatches.append(f"{where}: {what}")
        self.n_miss = getattr(self, "n_miss", 0) + 1

    @property
    def n_mismatches(self) -> int:
        return getattr(self, "n_miss", 0)

    def summary(self) -> dict:
        return {"scans": len(self.scans), "viewpoints": len(self.viewpoints), "records": self.records,
                "states": self.states, "navigable_locations": self.locations, "duet_candidates": self.candidates,
                "records_by_mode": self.by_mode, "exact_mismatches": self.n_mismatches,
                "first_mismatches": self.mismatches[:10], "max_abs_diff": self.max_diff}  # fmt: skip


def compare_states(t: Tally, where: str, real: list, ours: list):
    if len(real) != len(ours):
        t.miss(where, f"batch of {len(ours)} states, real {len(real)}")
        return
    for b, (r, o) in enumerate(zip(real, ours)):
        w = f"{where} [{b}]"
        t.states += 1
        for k, name in ((0, "scanId"), (1, "step"), (4, "viewIndex")):
            if r[k] != o[k]:
                t.miss(w, f"{name} {o[k]!r}, real {r[k]!r}")
        t.diff("heading", r[2], o[2])
        t.diff("elevation", r[3], o[3])
        for rl, ol, label in [(r[5], o[5], "location")] + [
            (rl, ol, f"navigableLocations[{i}]") for i, (rl, ol) in enumerate(zip(r[6], o[6]))
        ]:
            t.locations += 1
            if rl[0] != ol[0] or rl[1] != ol[1]:
                t.miss(w, f"{label} {ol[0]} (ix {ol[1]}), real {rl[0]} (ix {rl[1]})")
            for f, a, c in zip(FIELDS, rl[2:], ol[2:]):
                t.diff(f, a, c)
        if len(r[6]) != len(o[6]):
            t.miss(w, f"{len(o[6])} navigableLocations, real {len(r[6])}: real {[x[0] for x in r[6]]}")


def compare_record(t: Tally, rec: dict, ms, sims: dict):
    mode = rec["mode"]
    t.records += 1
    t.by_mode[mode] = t.by_mode.get(mode, 0) + 1
    t.scans.add(rec["scan"])
    if mode == "duet":
        t.viewpoints.add((rec["scan"], rec["viewpoint"]))
        where = f"duet {rec['scan']} {rec['viewpoint']}"
        try:
            states, cands = duet_candidates(sims["duet"], rec["scan"], rec["viewpoint"])
        except Exception as exc:  # a refused call is a difference, reported, not a crash of the check
            t.miss(where, f"{type(exc).__name__}: {exc}")
            return
        compare_states(t, where, rec["states"], states)
        real_c = rec["candidates"]
        t.candidates += len(real_c)
        if [(c[0], c[1], c[2]) for c in real_c] != [(c[0], c[1], c[2]) for c in cands]:
            t.miss(where, f"candidates {[(c[0][:8], c[1], c[2]) for c in cands]}, real "
                          f"{[(c[0][:8], c[1], c[2]) for c in real_c]}")  # fmt: skip
        for rc, oc in zip(real_c, cands):
            t.diff("cand_heading", rc[3], oc[3])
            t.diff("cand_elevation", rc[4], oc[4])
            t.diff("cand_distance", rc[5], oc[5])
        return
    calls = rec["calls"]
    where = f"{mode} {rec['scan']} {calls}"
    for vp in calls[0][2]:
        t.viewpoints.add((rec["scan"], vp))
    try:
        ours = run_calls(sims[mode], calls)
    except Exception as exc:
        t.miss(where, f"{type(exc).__name__}: {exc}")
        return
    compare_states(t, where, rec["states"], ours)


def compare_stream(lines, ms, connectivity: str, progress: bool = False) -> Tally:
    sims = {m: new_sim(ms, connectivity, m, 4 if m == "batch" else 1) for m in MODES}
    t = Tally()
    last, t0 = None, time.time()
    for line in lines:
        rec = json.loads(line)
        if progress and rec["scan"] != last:
            last = rec["scan"]
            print(f"  {len(t.scans) + 1:3d} {last}  ({time.time() - t0:.0f} s, {t.records} records, "
                  f"{t.n_mismatches} mismatches)", file=sys.stderr, flush=True)  # fmt: skip
        compare_record(t, rec, ms, sims)
    return t


def check(args) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    import MatterSim as ours

    if str(ours.__file__).endswith(".so"):
        print(f"check: `import MatterSim` gave the real simulator ({ours.__file__}), not qad's", file=sys.stderr)
        return 2
    connectivity = os.path.join(args.data, "connectivity")
    if args.scans:
        scans = args.scans.split(",")
    else:
        with open(os.path.join(connectivity, "scans.txt")) as f:
            scans = f.read().split()
    cache = Path(os.environ.get("QAD_CACHE", Path.home() / ".cache" / "qad")).expanduser()
    build = Path(args.build or cache / "mattersim" / "build")
    if not list(build.glob("MatterSim*.so")):
        print(
            f"check: no MatterSim*.so in {build}: run tools/build_mattersim.sh (make simulator-build)", file=sys.stderr
        )
        return 2
    cmd = [args.python, os.path.abspath(__file__), "record", "--connectivity", connectivity, "--scans", ",".join(scans)]
    if args.fixture:
        cmd.append("--light")
    env = dict(os.environ, PYTHONPATH=str(build), OMP_NUM_THREADS="1")
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env, bufsize=1 << 20)
    assert proc.stdout is not None
    kept = []
    lines = (kept.append(line) or line for line in proc.stdout) if args.fixture else proc.stdout
    tally = compare_stream(lines, ours, connectivity, progress=True)
    if proc.wait() != 0:
        print(f"check: the real simulator's recorder failed (exit {proc.returncode})", file=sys.stderr)
        return 1
    summary = tally.summary()
    summary["seconds"] = round(time.time() - t0, 1)
    summary["real_module"] = str(next(build.glob("MatterSim*.so")))
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.fixture:
        tmp = args.fixture + ".tmp"
        with gzip.open(tmp, "wt") as f:
            f.writelines(kept)
        os.replace(tmp, args.fixture)
        print(f"fixture: {args.fixture} ({os.path.getsize(args.fixture)} bytes, {len(kept)} records)", file=sys.stderr)
    return 0 if tally.n_mismatches == 0 else 1


def qad_candidates(args) -> int:
    """qad's own graph candidates (qad.data.graph: what NavEnv observes) against those DUET-style code derives from
    qad's MatterSim (the same as the real simulator's, above): sets, view index, order, absolute angles, distance."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    import MatterSim as ours
    from qad.data.graph import load_graph

    connectivity = os.path.join(args.data, "connectivity")
    with open(os.path.join(connectivity, "scans.txt")) as f:
        scans = args.scans.split(",") if args.scans else f.read().split()
    sim = new_sim(ours, connectivity, "duet")
    worst = {"heading": 0.0, "elevation": 0.0, "distance": 0.0}
    out: dict = {"scans": len(scans), "viewpoints": 0, "candidates": 0, "set_differs": 0, "view_index_differs": 0,
                 "order_differs_viewpoints": 0, "max_abs_diff": worst}  # fmt: skip
    for scan in scans:
        graph = load_graph(os.path.join(connectivity, f"{scan}_connectivity.json"), cache=None)
        for vp in graph.viewpoints:
            out["viewpoints"] += 1
            _, duet = duet_candidates(sim, scan, vp)
            mine = {c.viewpoint: c for c in graph.candidates(vp)}
            out["candidates"] += len(duet)
            if set(mine) != {c[0] for c in duet}:
                out["set_differs"] += 1
                continue
            if [c.viewpoint for c in graph.candidates(vp)] != [c[0] for c in duet]:
                out["order_differs_viewpoints"] += 1
            for c in duet:
                q = mine[c[0]]
                out["view_index_differs"] += int(q.view_index != c[1])
                dh = abs((q.heading - c[3] + math.pi) % (2 * math.pi) - math.pi)
                worst["heading"] = max(worst["heading"], dh)
                worst["elevation"] = max(worst["elevation"], abs(q.elevation - c[4]))
                dist = math.dist((c[6], c[7], c[8]), tuple(graph.positions[graph.idx(vp)]))
                worst["distance"] = max(worst["distance"], abs(q.distance - dist))
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def qad_headings(args) -> int:
    """NavEnv's ``simulator`` heading rule against qad's MatterSim driven as DUET drives it: at every viewpoint, the
    start (``newEpisode`` at several headings, discretised views) and the move to every candidate (``newEpisode``
    at the candidate's view); the agent's heading and elevation, start and after each move."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    import MatterSim as ours
    from qad.data.annotations import Episode
    from qad.data.graph import GraphStore
    from qad.env.env import NavEnv

    connectivity = os.path.join(args.data, "connectivity")
    with open(os.path.join(connectivity, "scans.txt")) as f:
        scans = args.scans.split(",") if args.scans else f.read().split()
    sim, env = new_sim(ours, connectivity, "duet"), NavEnv(GraphStore(args.data, cache=None), heading_rule="simulator")
    starts = (0.0, 1.3, 3.2, 5.1, -0.7, 7.5, math.pi / 12, 11 * math.pi / 12)
    out: dict = {"scans": len(scans), "viewpoints": 0, "starts": 0, "moves": 0, "differ": 0, "max_abs_diff": 0.0}

    def compare() -> None:
        state = sim.getState()[0]
        agent = env.agents[0]
        diff = max(abs((agent.heading - state.heading + math.pi) % (2 * math.pi) - math.pi),
                   abs(agent.elevation - state.elevation))  # fmt: skip
        out["max_abs_diff"] = max(out["max_abs_diff"], diff)
        out["differ"] += int(diff > 1e-6)

    for scan in scans:
        for vp in included_viewpoints(connectivity, scan):
            out["viewpoints"] += 1
            for h in starts:
                sim.newEpisode([scan], [vp], [h], [0.0])
                env.reset([Episode("start", "r2r", scan, [vp], h, "")])
                compare()
                out["starts"] += 1
            _, duet = duet_candidates(sim, scan, vp)
            for cand in duet:
                point = cand[1]
                sim.newEpisode([scan], [cand[0]], [(point % 12) * math.radians(30)], [(point // 12 - 1) * math.radians(30)])
                env.reset([Episode("move", "r2r", scan, [vp], 0.0, "")])
                env.step([cand[0]])
                compare()
                out["moves"] += 1
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd")
    r = sub.add_parser("record", help="run the protocol on whatever `import MatterSim` gives; JSON lines out")
    r.add_argument("--connectivity", required=True)
    r.add_argument("--scans", required=True, help="comma-separated scan ids")
    r.add_argument("--out", help="file (.gz: gzip); default stdout")
    r.add_argument("--light", action="store_true", help="fewer starts (the test fixture)")
    sub.add_parser("qad-candidates", help="qad's graph candidates against DUET-style ones from qad's MatterSim")
    sub.add_parser("qad-headings", help="NavEnv's simulator heading rule against qad's MatterSim moved as DUET does")
    p.add_argument("--data", default="../shared/data", help="data root with connectivity/ (default ../shared/data)")
    p.add_argument("--scans", help="comma-separated scan ids (default: all in connectivity/scans.txt)")
    p.add_argument("--build", help="folder of the real MatterSim*.so (default: qad's cache, mattersim/build)")
    p.add_argument("--python", default="/usr/bin/python3", help="the python the real module was built for")
    p.add_argument("--out", help="write the summary JSON here too")
    p.add_argument("--fixture", help="also save the real simulator's records (light protocol) here, .jsonl.gz")
    args = p.parse_args(argv)
    if args.cmd == "qad-candidates":
        return qad_candidates(args)
    if args.cmd == "qad-headings":
        return qad_headings(args)
    return record(args) if args.cmd == "record" else check(args)


if __name__ == "__main__":
    sys.exit(main())
