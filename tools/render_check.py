#!/usr/bin/env python3
"""Hold qad's renderer (qad.data.render) to the real Matterport3D Simulator, pixel by pixel (not a test).

    .venv/bin/python tools/render_check.py [--build DIR] [--fixture tests/fixtures/render/views.npz]

Makes synthetic skyboxes (a colour per face, a gradient across each face, a grid, an orientation mark) in the
simulator's layout in a temporary folder with a small connectivity file (two viewpoints with different
poses), renders every one of the 36 discretized views and a few off-grid angles with the simulator built by
tools/build_mattersim.sh (OSMesa; default ``${QAD_CACHE:-~/.cache/qad}/mattersim/build``) and with qad, and
prints PSNR and the largest pixel error per view. The faces are written as PNG data under the simulator's
``_skybox_small.jpg`` name (OpenCV and PIL both read a file by its content), so that both renderers sample the
same texels and only the rendering is compared. ``--fixture`` also records a low-resolution run (faces,
poses, angles and the simulator's images) for tests/test_render.py.

The simulator runs in a child process under the Python it was built for (``--python``, default
/usr/bin/python3; it needs only numpy there).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

SCAN = "synthScan0001"
VIEWPOINTS = ("aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbb")
OFF_GRID = ((0.3, 0.17), (2.0, -0.5), (4.4, 0.8), (5.9, -0.9))  # extra (heading, elevation) pairs, radians


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# the dataset's poses map the skybox's y-up frame to the world's z-up one, then turn about z
AXES = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])


def poses() -> list[np.ndarray]:
    out = []
    for yaw, tilt, pos in ((0.365, 0.0, (1.0, 2.0, 1.5)), (-1.31, 0.02, (3.0, 2.5, 1.5))):
        pose = np.eye(4)
        pose[:3, :3] = rot_x(tilt) @ rot_z(yaw) @ AXES
        pose[:3, 3] = pos
        out.append(pose.astype(np.float32).astype(np.float64))
    return out


def pattern(size: int, seed: int) -> np.ndarray:
    """Six faces [6, S, S, 3] uint8: a colour per face, a gradient along s (red) and t (green), a grid of
    1-pixel lines every S/8 and a mark near each face's first row and column (a flip shows)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, size)[None, :]
    t = np.linspace(0.0, 1.0, size)[:, None]
    faces = []
    for i in range(6):
        base = rng.integers(30, 150, size=3).astype(np.float64)
        img = np.empty((size, size, 3))
        img[..., 0] = base[0] + 90 * s
        img[..., 1] = base[1] + 90 * t
        img[..., 2] = base[2] + 40 * (i / 5.0) + 20 * s * t
        step = max(size // 8, 2)
        img[::step, :, :] = 250 - 30 * i
        img[:, ::step, :] = 20 + 30 * i
        m = max(size // 16, 2)
        img[m : 3 * m, m : 2 * m] = (255, 255 - 40 * i, 0)
        faces.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    return np.stack(faces)


def write_dataset(folder: Path, faces: np.ndarray, vp_poses: list[np.ndarray], jpeg: bool) -> tuple[Path, Path]:
    from PIL import Image

    data = folder / "data"
    conn = folder / "connectivity"
    sky = data / SCAN / "matterport_skybox_images"
    sky.mkdir(parents=True)
    conn.mkdir(parents=True)
    records = []
    for k, (vp, pose) in enumerate(zip(VIEWPOINTS, vp_poses)):
        strip = np.concatenate(list(faces[k]), axis=1)
        name = sky / f"{vp}_skybox_small.jpg"
        if jpeg:  # a real JPEG: each side decodes it with its own library (OpenCV's, PIL's libjpeg)
            Image.fromarray(strip).save(name, format="JPEG", quality=95)
        else:  # PNG bytes under the .jpg name: both read a file by its content, so both sample the same texels
            Image.fromarray(strip).save(name, format="PNG")
        records.append(
            {
                "image_id": vp,
                "pose": [float(x) for x in pose.reshape(-1)],
                "included": True,
                "visible": [j != k for j in range(len(VIEWPOINTS))],
                "unobstructed": [j != k for j in range(len(VIEWPOINTS))],
                "height": 1.5,
            }
        )
    (conn / "scans.txt").write_text(SCAN + "\n")
    (conn / f"{SCAN}_connectivity.json").write_text(json.dumps(records))
    return data, conn


def angles() -> tuple[np.ndarray, np.ndarray]:
    from qad.data.render import discrete_views

    h, e = discrete_views()
    return np.concatenate([h, [a for a, _ in OFF_GRID]]), np.concatenate([e, [b for _, b in OFF_GRID]])


WORKER = r"""
import sys, json, numpy as np
sys.path.insert(0, sys.argv[1])
import MatterSim
spec = json.loads(sys.argv[2])
sim = MatterSim.Simulator()
sim.setDatasetPath(spec["data"])
sim.setNavGraphPath(spec["conn"])
sim.setCameraResolution(spec["width"], spec["height"])
sim.setCameraVFOV(spec["vfov"])
sim.setElevationLimits(-1.5, 1.5)
sim.setDiscretizedViewingAngles(False)
sim.setRenderingEnabled(True)
sim.setPreloadingEnabled(False)
sim.setBatchSize(1)
sim.initialize()
out = []
for vp in spec["viewpoints"]:
    views = []
    for h, e in zip(spec["headings"], spec["elevations"]):
        sim.newEpisode([spec["scan"]], [vp], [h], [e])
        state = sim.getState()[0]
        views.append(np.array(state.rgb, copy=True)[:, :, ::-1])  # BGR -> RGB
    out.append(np.stack(views))
np.save(spec["out"], np.stack(out))
"""


def simulate(build: Path, python: str, folder: Path, data: Path, conn: Path, camera, heads, elevs, vps) -> np.ndarray:
    out = folder / f"sim-{camera.width}x{camera.height}.npy"
    spec = {
        "data": str(data),
        "conn": str(conn),
        "scan": SCAN,
        "viewpoints": list(vps),
        "width": camera.width,
        "height": camera.height,
        "vfov": camera.vfov,
        "headings": [float(h) for h in heads],
        "elevations": [float(e) for e in elevs],
        "out": str(out),
    }
    subprocess.run([python, "-c", WORKER, str(build), json.dumps(spec)], check=True)
    return np.load(out)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * math.log10(255.0**2 / mse)


def run(
    build: Path, python: str, face: int, camera, keep: Path | None = None, only: int | None = None, jpeg: bool = False
) -> dict:
    from qad.data.render import load_skybox, pose_rotation, render_views

    heads, elevs = angles()
    vp_poses = poses()
    faces = np.stack([pattern(face, seed=k) for k in range(len(VIEWPOINTS))])
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        data, conn = write_dataset(folder, faces, vp_poses, jpeg)
        chosen = list(range(len(VIEWPOINTS))) if only is None else [only]
        sim = simulate(build, python, folder, data, conn, camera, heads, elevs, [VIEWPOINTS[k] for k in chosen])
        ours = []
        for k in chosen:
            vp = VIEWPOINTS[k]
            loaded = load_skybox(data, SCAN, vp, face_size=None)
            assert jpeg or np.array_equal(loaded, faces[k]), "skybox read back differs from what was written"
            ours.append(render_views(loaded, heads, elevs, camera, pose_rotation(vp_poses[k])))
    qad = np.stack(ours)
    rows = []
    for i, k in enumerate(chosen):
        for v in range(len(heads)):
            err = np.abs(qad[i, v].astype(int) - sim[i, v].astype(int))
            rows.append(
                {
                    "viewpoint": k,
                    "view": v,
                    "heading": float(heads[v]),
                    "elevation": float(elevs[v]),
                    "psnr": psnr(qad[i, v], sim[i, v]),
                    "max": int(err.max()),
                    "over2": int((err.max(axis=-1) > 2).sum()),
                }
            )
    if keep is not None:
        keep.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            keep,
            faces=faces[chosen],
            poses=np.stack(vp_poses)[chosen],
            headings=heads,
            elevations=elevs,
            camera=np.array([camera.width, camera.height, camera.vfov]),
            sim=sim,
        )
    return {"face": face, "camera": [camera.width, camera.height, camera.vfov], "jpeg": jpeg, "rows": rows}


def report(result: dict) -> None:
    rows = result["rows"]
    w, h, vfov = result["camera"]
    kind = "JPEG" if result["jpeg"] else "PNG"
    print(f"{kind} faces {result['face']} px, views {w}x{h}, vfov {math.degrees(vfov):.1f} deg: {len(rows)} views")
    print("vp view heading elev   PSNR dB  max  pixels>2/255")
    for r in rows:
        print(
            f"{r['viewpoint']:2d} {r['view']:4d} {math.degrees(r['heading']):7.1f} {math.degrees(r['elevation']):5.1f}"
            f" {r['psnr']:8.2f} {r['max']:4d} {r['over2']:6d}"
        )
    finite = [r["psnr"] for r in rows if math.isfinite(r["psnr"])]
    print(
        f"summary: min PSNR {min(finite) if finite else float('inf'):.2f} dB, max error {max(r['max'] for r in rows)}"
        f", views with PSNR >= 40 or max <= 2: {sum(r['psnr'] >= 40 or r['max'] <= 2 for r in rows)}/{len(rows)}"
    )


def main() -> int:
    from qad.data.render import Camera

    cache = Path(os.environ.get("QAD_CACHE", Path.home() / ".cache" / "qad"))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--build", type=Path, default=cache / "mattersim" / "build", help="folder with MatterSim*.so")
    ap.add_argument("--python", default="/usr/bin/python3", help="the Python the simulator was built for")
    ap.add_argument("--face", type=int, default=512, help="face size of the full check (the simulator's 512)")
    ap.add_argument("--fixture", type=Path, default=None, help="also record a 64 x 48 run of one viewpoint here (.npz)")
    ap.add_argument("--json", type=Path, default=None, help="write the per-view numbers here")
    ap.add_argument("--jpeg", action="store_true", help="also run the full check on JPEG-encoded skyboxes")
    args = ap.parse_args()
    if not list(args.build.glob("MatterSim*.so")):
        print(f"no MatterSim*.so in {args.build} (build it with tools/build_mattersim.sh)", file=sys.stderr)
        return 2
    results = [run(args.build, args.python, args.face, Camera())]
    report(results[0])
    if args.jpeg:
        results.append(run(args.build, args.python, args.face, Camera(), jpeg=True))
        report(results[-1])
    if args.fixture is not None:
        fixture_camera = Camera(64, 48, math.radians(60))
        results.append(run(args.build, args.python, 64, fixture_camera, keep=args.fixture, only=1))
        report(results[-1])
        print(f"fixture: {args.fixture} ({args.fixture.stat().st_size / 1024:.0f} KB)")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
