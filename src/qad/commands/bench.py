"""``qad bench <name>``: benchmarks, one sub-subcommand each.

``qad bench efficiency`` is defined here. To add another (say ``qad bench env``), create
``qad/commands/bench_env.py`` with ``register_bench(bench_subparsers)`` that adds its parser and sets
``func``; every ``qad.commands.bench_*`` module is picked up, nothing here needs editing.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
from pathlib import Path

from ..errors import ConfigError
from .common import nonnegative_int, positive_int

DEFAULT_PRESETS = ("teacher", "student", "dense", "shared", "teacher-small", "student-small")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench", help="benchmarks (efficiency, ...)", description="Benchmarks; see `qad bench <name> --help`."
    )
    bench = parser.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=type(parser))
    _register_efficiency(bench)
    from .. import commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("bench_"):
            module = importlib.import_module(f"{commands.__name__}.{info.name}")
            module.register_bench(bench)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)


def _register_efficiency(bench) -> None:
    p = bench.add_parser(
        "efficiency",
        help="Params, GFLOPs (thop and FlopCounterMode) and steps/s per preset",
        description="One decision step (panorama encoding + navigation) under the paper's "
        "protocol: GFLOPs at batch 8, instruction 44 tokens, 3 candidates, 6 visited nodes; "
        "latency at batch 1, FP32, median after warm-up. Random weights.",
    )
    p.add_argument(
        "--presets",
        nargs="+",
        metavar="NAME",
        default=list(DEFAULT_PRESETS),
        help=f"presets to measure (default: {' '.join(DEFAULT_PRESETS)})",
    )
    p.add_argument("--out", metavar="JSON", default=None, help="also write the results as JSON")
    p.add_argument("--threads", type=positive_int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--repeats", type=positive_int, default=50, help="timed steps per preset (default 50)")
    p.add_argument("--warmup", type=nonnegative_int, default=10, help="untimed steps first (default 10)")
    p.add_argument(
        "--backend",
        choices=("torch", "onnxruntime"),
        default="torch",
        help="torch: PyTorch eager only (default). onnxruntime: also export every preset to ONNX "
        "(qad.export.onnx) and time it in onnxruntime (CPU, same threads) in FP32 and after dynamic "
        "INT8 quantisation (always both), steps/s at batch 1 next to torch eager in the same "
        "interleaved rounds",
    )
    p.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall: elapsed time (default). cpu: CPU time of the timing thread, with --threads 1 "
        "only; robust to other processes holding the cores",
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu; cuda: torch backend, wall clock)")
    p.add_argument(
        "--map-sizes",
        nargs="+",
        type=positive_int,
        default=[6, 30, 90],
        metavar="N",
        help="visited-node counts of the map-size table (default 6 30 90)",
    )
    p.add_argument(
        "--no-field",
        action="store_true",
        help="skip the field's reading (raw thop MACs per module, with and without the text encoder, "
        "and the map-size table)",
    )
    p.set_defaults(func=_run_efficiency)


def _run_efficiency(args) -> int:
    from ..models.config import list_presets

    unknown = [name for name in args.presets if name not in list_presets()]
    if unknown:
        raise ConfigError(f"unknown preset(s) {', '.join(unknown)}: choose from {', '.join(list_presets())}")
    from ..eval.efficiency import backend_table, benchmark, markdown_table, ratio_lines
    from ..paths import atomic_write_text

    if args.out:  # before the benchmark: a bad --out fails first, in one line
        from ..train.rundir import check_out_file

        check_out_file(args.out)
    result = benchmark(
        args.presets,
        threads=args.threads,
        repeats=args.repeats,
        warmup=args.warmup,
        backend=args.backend,
        clock=args.clock,
        device=args.device,
    )
    proto = result["protocol"]
    print(
        f"One decision step; GFLOPs at batch {proto['gflops_batch']}, latency at batch 1 FP32 ({proto['clock']} "
        f"clock), {proto['threads']} threads, median of {proto['repeats']}, torch {proto['torch']}.\n"
    )
    print(markdown_table(result))
    for line in ratio_lines(result):
        print(f"- {line}")
    if args.backend == "onnxruntime":
        print(
            f"\nBackends at batch 1 (onnxruntime {proto['onnxruntime']}, CPUExecutionProvider; INT8: "
            f"{proto['int8']}):\n"
        )
        print(backend_table(result))
    if not args.no_field:
        from ..eval.efficiency import field_report, field_tables

        result["field"] = field_report(args.presets, map_sizes=args.map_sizes, device=args.device)
        print("\nThe field's reading (MAGIC, GOAT, the paper's tables print thop's MACs as \"GFLOPs\"):\n")
        print(field_tables(result["field"]))
    if args.out:
        atomic_write_text(Path(args.out), json.dumps(result, indent=2) + "\n")
    return 0
