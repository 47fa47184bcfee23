"""Run DUET's own environment code (map_nav_src/r2r/env.py of cshizhe/VLN-DUET, unchanged, read from a fetched copy
that is never committed) on qad's `MatterSim` and on the real simulator, and compare what it produces.

    python tools/duet_env_check.py --duet /path/to/VLN-DUET.git --data ../shared/data --split val_unseen

DUET's R2RNavBatch is built as its training script builds it (64 simulators of batch size 1, discretised views,
640x480, vfov 60) over the R2R split, one instruction per path, with zero image features (the simulator never sees
them). Two agents walk every episode: a teacher that takes the candidate on the shortest path and moves as DUET's
agent does (``newEpisode`` at the candidate's view angles, r2r/agent.py make_equiv_action), and a wanderer that
takes candidate ``(7 t + i) mod n`` for 6 steps. Each observation's viewpoint, view index, heading, elevation and
candidate list (``make_candidate``: ids, view, ``idx``, angles, distance, position) is recorded, and DUET's own
``eval_metrics`` scores both agents. The two runs must agree exactly on every id and index, and on every angle and
metric to float precision.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tarfile
import time
import types
from io import BytesIO
from pathlib import Path

STEPS = 20
WANDER_STEPS = 6


class ZeroFeatures:
    """DUET's feature database, without features: 36 zero views (the simulator's behaviour does not depend on them)."""

    def get_image_feature(self, scan, viewpoint):
        import numpy as np

        return np.zeros((36, 8), dtype=np.float32)


def obs_rec(ob) -> list:
    cands = [[c["viewpointId"], c["pointId"], c["idx"], c["heading"], c["elevation"], c.get("distance", -1.0),
              *c["position"]]
             for c in ob["candidate"]]  # fmt: skip
    return [ob["instr_id"], ob["viewpoint"], ob["viewIndex"], ob["heading"], ob["elevation"], cands]


def rollout(env, n_batches: int, teacher: bool, log: list) -> list:
    preds = []
    env.reset_epoch()
    for _ in range(n_batches):
        obs = env.reset()
        traj = [{"instr_id": ob["instr_id"], "trajectory": [[ob["viewpoint"]]]} for ob in obs]
        ended = [False] * len(obs)
        for t in range(STEPS if teacher else WANDER_STEPS):
            log.extend(obs_rec(ob) for ob in obs)
            for i, ob in enumerate(obs):
                if ended[i]:
                    continue
                cands = ob["candidate"]
                if teacher:
                    if ob["viewpoint"] == ob["gt_path"][-1]:
                        ended[i] = True
                        continue
                    nxt = env.shortest_paths[ob["scan"]][ob["viewpoint"]][ob["gt_path"][-1]][1]
                    pick = [c for c in cands if c["viewpointId"] == nxt]
                    if not pick:
                        raise RuntimeError(f"{ob['instr_id']}: the next viewpoint {nxt} is not a candidate")
                    cand = pick[0]
                else:
                    cand = cands[(7 * t + i) % len(cands)]
                view = cand["pointId"]  # DUET's make_equiv_action: a new episode at the candidate's view
                heading, elevation = (view % 12) * math.radians(30), (view // 12 - 1) * math.radians(30)
                env.env.sims[i].newEpisode([ob["scan"]], [cand["viewpointId"]], [heading], [elevation])
                traj[i]["trajectory"].append([cand["viewpointId"]])
            if all(ended):
                break
            obs = env._get_obs()
        preds.extend(traj)
    unique = {p["instr_id"]: p for p in preds}  # the last batch wraps around to the first episodes
    return list(unique.values())


def worker(args) -> int:
    if args.sim == "real":
        sys.path.insert(0, args.build)
    sys.path.insert(0, args.src)
    sys.modules.setdefault("jsonlines", types.ModuleType("jsonlines"))  # imported by utils/data.py, not used here
    import MatterSim

    is_real = str(MatterSim.__file__).endswith(".so")
    if is_real != (args.sim == "real"):
        print(f"worker: `import MatterSim` gave {MatterSim.__file__} for --sim {args.sim}", file=sys.stderr)
        return 2
    from r2r.env import R2RNavBatch

    with open(os.path.join(args.data, "R2R", f"R2R_{args.split}.json")) as f:
        paths = json.load(f)
    items = []
    for item in paths[: args.limit or None]:
        new = {k: v for k, v in item.items() if k != "instructions"}
        new.update(instr_id=f"{item['path_id']}_0", instruction=item["instructions"][0], instr_encoding=[101, 102])
        items.append(new)
    t0 = time.time()
    env = R2RNavBatch(ZeroFeatures(), items, os.path.join(args.data, "connectivity"), batch_size=args.batch_size,
                      angle_feat_size=4, seed=0, name=args.split)  # fmt: skip
    n_batches = math.ceil(len(items) / args.batch_size)
    out: dict = {"module": MatterSim.__file__, "episodes": len(items)}
    for name, teacher in (("teacher", True), ("wander", False)):
        log: list = []
        preds = rollout(env, n_batches, teacher, log)
        avg, _ = env.eval_metrics(preds)
        out[name] = {"observations": log, "metrics": {k: float(v) for k, v in avg.items()}, "predictions": len(preds)}
    out["seconds"] = round(time.time() - t0, 1)
    Path(args.out).write_text(json.dumps(out))
    return 0


def duet_source(mirror: str, cache: Path) -> Path:
    """DUET's map_nav_src, unpacked from the bare mirror into qad's cache folder (not the repository)."""
    commit = subprocess.run(["git", "--git-dir", mirror, "rev-parse", "HEAD"], capture_output=True, text=True,
                            check=True).stdout.strip()  # fmt: skip
    dest = cache / "mattersim" / "duet" / commit[:12]
    if not (dest / "map_nav_src" / "r2r" / "env.py").is_file():
        tar = subprocess.run(["git", "--git-dir", mirror, "archive", "HEAD", "map_nav_src"], capture_output=True,
                             check=True).stdout  # fmt: skip
        tmp = dest.with_name(dest.name + ".tmp")
        with tarfile.open(fileobj=BytesIO(tar)) as tf:
            tf.extractall(tmp, filter="data")
        tmp.rename(dest)
    return dest / "map_nav_src"


def compare(real: dict, ours: dict) -> dict:
    summary: dict = {"episodes": real["episodes"]}
    for name in ("teacher", "wander"):
        r, o = real[name], ours[name]
        diffs = {"heading": 0.0, "elevation": 0.0, "cand_angle": 0.0, "cand_distance": 0.0, "position": 0.0}
        mismatches, n_cands = [], 0
        if len(r["observations"]) != len(o["observations"]):
            mismatches.append(f"{len(o['observations'])} observations, real {len(r['observations'])}")
        for ro, oo in zip(r["observations"], o["observations"]):
            if ro[:3] != oo[:3] or [c[:3] for c in ro[5]] != [c[:3] for c in oo[5]]:
                mismatches.append(f"{ro[0]} at {ro[1]}: ours {oo[:3]} {[c[:3] for c in oo[5]]}")
                continue
            diffs["heading"] = max(diffs["heading"], abs(ro[3] - oo[3]))
            diffs["elevation"] = max(diffs["elevation"], abs(ro[4] - oo[4]))
            for rc, oc in zip(ro[5], oo[5]):
                n_cands += 1
                diffs["cand_angle"] = max(diffs["cand_angle"], abs(rc[3] - oc[3]), abs(rc[4] - oc[4]))
                diffs["cand_distance"] = max(diffs["cand_distance"], abs(rc[5] - oc[5]))
                diffs["position"] = max(diffs["position"], *(abs(a - b) for a, b in zip(rc[6:], oc[6:])))
        metric_diff = max(abs(r["metrics"][k] - o["metrics"][k]) for k in r["metrics"])
        summary[name] = {"observations": len(r["observations"]), "candidates": n_cands, "mismatches": len(mismatches),
                         "first_mismatches": mismatches[:5], "max_abs_diff": diffs, "metrics_real": r["metrics"],
                         "metrics_max_abs_diff": metric_diff}  # fmt: skip
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duet", help="bare git mirror of cshizhe/VLN-DUET (or $DUET_MIRROR)")
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--limit", type=int, default=0, help="first N paths of the split (default all)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--build", help="folder of the real MatterSim*.so (default: qad's cache, mattersim/build)")
    p.add_argument("--out", help="summary JSON")
    p.add_argument("--sim", choices=["real", "qad"], help=argparse.SUPPRESS)  # a worker
    p.add_argument("--src", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    cache = Path(os.environ.get("QAD_CACHE", Path.home() / ".cache" / "qad")).expanduser()
    args.build = args.build or str(cache / "mattersim" / "build")
    if args.sim:
        return worker(args)
    mirror = args.duet or os.environ.get("DUET_MIRROR")
    if not mirror:
        p.error("--duet (a bare git mirror of cshizhe/VLN-DUET) or $DUET_MIRROR is required")
    src = duet_source(mirror, cache)
    runs = {}
    procs = {}
    for sim in ("real", "qad"):
        out = cache / "mattersim" / f"duet_{sim}_{args.split}.json"
        cmd = [sys.executable, os.path.abspath(__file__), "--sim", sim, "--src", str(src), "--data", args.data,
               "--split", args.split, "--limit", str(args.limit), "--batch-size", str(args.batch_size),
               "--build", args.build, "--out", str(out)]  # fmt: skip
        env = dict(os.environ, OMP_NUM_THREADS="1")
        env.pop("PYTHONPATH", None)
        procs[sim] = (subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL), out)
    for sim, (proc, out) in procs.items():
        if proc.wait() != 0:
            print(f"duet_env_check: the {sim} run failed (exit {proc.returncode})", file=sys.stderr)
            return 1
        runs[sim] = json.loads(out.read_text())
    summary = compare(runs["real"], runs["qad"])
    summary["seconds"] = {k: v["seconds"] for k, v in runs.items()}
    summary["duet_commit"] = src.parent.name
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0 if all(summary[n]["mismatches"] == 0 for n in ("teacher", "wander")) else 1


if __name__ == "__main__":
    sys.exit(main())
