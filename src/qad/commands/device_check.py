"""``make device-check``: the GPU path proven on one GPU in at most about 8 minutes.

Stages, each a subprocess with its own time limit, its output in ``OUT/<stage>.log`` and its result in
``OUT/summary.json`` (rc, seconds, skipped and why):

1. ``tests``: the CUDA-marked tests (``pytest -m cuda``: bf16 training steps, a save/resume, ``predict`` on the
   GPU equal to the CPU within tolerance);
2. ``features``: the view features of the real data root (built from its REVERIE boxes when it has none);
3. ``bench-train``: ``qad bench train`` for teacher / student / dense on that root;
4. ``bench-efficiency``: ``qad bench efficiency --device <device>`` for the same presets;
5. ``paper-teacher``: ``--train-minutes`` (4) of paper-size teacher training (``teacher-paper``, recipe
   ``paper-r2r``) on the real R2R graphs, cut to what ``--total-minutes`` (8) leaves.

``--device cpu --budget tiny`` is the dry run (a test runs it on the tiny root): the same stages with the small
presets and a few iterations; the CUDA tests skip with their reason. ``--device cuda`` on a machine without
CUDA writes a summary that says so and skips every stage (exit 0).

    python -m qad.commands.device_check --out DIR [--device cuda] [--data-root ../shared/data] [--train-minutes 4]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

FULL_PRESETS = ("teacher", "student", "dense")
TINY_PRESETS = ("student-small",)


TRAIN_TAIL_S = 75  # paper-teacher: start-up, data, the final validation and checkpoint after its time budget


def _tests_command(args, out: Path) -> list[str]:
    """The CUDA-marked tests, one process, their report in ``out/tests.xml``."""
    return [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-n",
        "0",
        "-m",
        "cuda",
        "-rs",
        "-p",
        "no:cacheprovider",
        str(Path(args.tests_dir)),
        "--junitxml",
        str(out / "tests.xml"),
    ]


def _bench_train_command(qad: list[str], presets: list[str], device: str, root: list[str], out: Path, tiny: bool):
    return [
        *qad,
        "bench",
        "train",
        "--presets",
        *presets,
        "--device",
        device,
        *root,
        "--batch-size",
        "2" if tiny else "12",
        "--iters",
        "1" if tiny else "5",
        "--warmup",
        "0" if tiny else "2",
        "--out",
        str(out / "bench_train.json"),
    ]


def _bench_efficiency_command(qad: list[str], presets: list[str], device: str, out: Path, tiny: bool) -> list[str]:
    return [
        *qad,
        "bench",
        "efficiency",
        "--presets",
        *presets,
        "--device",
        device,
        "--repeats",
        "1" if tiny else "20",
        "--warmup",
        "0" if tiny else "5",
        "--map-sizes",
        *(("6",) if tiny else ("6", "30", "90")),
        "--out",
        str(out / "efficiency.json"),
    ]


def _paper_teacher_command(qad: list[str], device: str, root: list[str], out: Path, tiny: bool, minutes: float):
    """Paper-size teacher training for ``minutes`` (tiny: two iterations of the small paper preset)."""
    train_iters = (
        ["--iters", "2", "--val-every", "0", "--val-max-episodes", "2"]
        if tiny
        else ["--iters", "100000", "--time-budget", f"{minutes:.2f}", "--val-every", "0", "--val-max-episodes", "100"]
    )
    return [
        *qad,
        "train",
        *root,
        "--config",
        "teacher-paper-small" if tiny else "teacher-paper",
        "--train-config",
        "paper-r2r",
        "--device",
        device,
        *train_iters,
        "--no-progress",
        "--out",
        str(out / "paper-teacher"),
    ]


def stages(args, remaining_s: float | None = None) -> list[tuple[str, list[str], float]]:
    """``(name, command, timeout_s)`` of every stage, in order. ``remaining_s`` (the total budget left when the
    training stage starts) shortens its time budget so that the whole check ends within ``--total-minutes``."""
    qad = [sys.executable, "-m", "qad"]
    out, device, tiny = Path(args.out), args.device, args.budget == "tiny"
    presets = list(TINY_PRESETS if tiny else FULL_PRESETS)
    root = ["--data-root", str(args.data_root)]
    minutes = args.train_minutes
    if remaining_s is not None:
        minutes = max(0.5, min(minutes, (remaining_s - TRAIN_TAIL_S) / 60))
    return [
        ("tests", _tests_command(args, out), 60 if tiny else 90),
        ("features", [*qad, "features", "build", *root], 60 if tiny else 100),
        ("bench-train", _bench_train_command(qad, presets, device, root, out, tiny), 60 if tiny else 70),
        ("bench-efficiency", _bench_efficiency_command(qad, presets, device, out, tiny), 60 if tiny else 70),
        (
            "paper-teacher",
            _paper_teacher_command(qad, device, root, out, tiny, minutes),
            120 if tiny else 60 * minutes + TRAIN_TAIL_S,
        ),
    ]


def run_stage(name: str, command: list[str], timeout: float, out: Path) -> dict:
    start = time.perf_counter()
    log = out / f"{name}.log"
    with open(log, "w") as fh:
        fh.write(" ".join(command) + "\n\n")
        fh.flush()
        try:
            rc: int | str = subprocess.run(command, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    tail = log.read_text(errors="replace").splitlines()[-5:]
    return {
        "rc": rc,
        "seconds": round(time.perf_counter() - start, 1),
        "command": " ".join(command),
        "log": str(log),
        "tail": tail,
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m qad.commands.device_check", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out",
        default=os.environ.get("OUT") or "runs/device-check",
        metavar="DIR",
        help="output folder (default $OUT, else runs/device-check)",
    )
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu (the dry run)")
    parser.add_argument(
        "--budget",
        choices=("full", "tiny"),
        default=None,
        help="full (the GPU check) or tiny (a few iterations); default full on cuda, tiny on cpu",
    )
    parser.add_argument(
        "--data-root",
        default=str(Path(__file__).resolve().parents[3].parent / "shared" / "data"),
        help="real data root (default ../shared/data)",
    )
    parser.add_argument("--train-minutes", type=float, default=4.0, help="paper-teacher training budget (default 4)")
    parser.add_argument(
        "--total-minutes",
        type=float,
        default=8.0,
        help="the whole check's budget: every stage's limit is cut to what is left, the training "
        "budget too (default 8)",
    )
    parser.add_argument(
        "--tests-dir",
        default=str(Path(__file__).resolve().parents[3] / "tests" / "test_paper.py"),
        help="where the CUDA-marked tests are (default tests/test_paper.py)",
    )
    parser.add_argument("--only", nargs="+", default=None, metavar="STAGE", help="run only these stages")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    args.budget = args.budget or ("full" if args.device.startswith("cuda") else "tiny")
    from qad.errors import QadError
    from qad.train.rundir import check_out_dir

    try:  # a file in the folder's place, or one under a file: one line, exit 2 (not a FileExistsError traceback)
        out = check_out_dir(args.out)
    except QadError as exc:
        print(f"device-check: error: {exc}", file=sys.stderr)
        return 2

    import torch

    summary = {
        "device": args.device,
        "budget": args.budget,
        "data_root": args.data_root,
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "torch": torch.__version__,
        "stages": {},
    }
    cuda_missing = args.device.startswith("cuda") and not torch.cuda.is_available()
    if args.device.startswith("cuda") and not cuda_missing:
        summary["gpu"] = torch.cuda.get_device_name(0)
    deadline = time.monotonic() + 60 * args.total_minutes
    for index, name in enumerate([stage[0] for stage in stages(args)]):
        if args.only and name not in args.only:
            continue
        _, command, timeout = stages(args, deadline - time.monotonic())[index]
        timeout = min(timeout, deadline - time.monotonic())
        if timeout <= 5:
            summary["stages"][name] = {"skipped": f"the {args.total_minutes:g}-minute budget is spent"}
            continue
        if cuda_missing:
            summary["stages"][name] = {
                "skipped": "no CUDA device is available (torch.cuda.is_available() is "
                "False): run `make device-check` on a GPU machine"
            }
            continue
        print(f"device-check: {name} ...", flush=True)
        summary["stages"][name] = result = run_stage(name, command, timeout, out)
        print(f"device-check: {name}: rc {result['rc']} in {result['seconds']} s", flush=True)
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    failed = [name for name, r in summary["stages"].items() if r.get("rc") not in (0, None)]
    if cuda_missing:
        print("device-check: skipped: no CUDA device is available", flush=True)
    print(f"device-check: summary in {out / 'summary.json'}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
