"""``qad bench rollout``: real-episode steps/s per model and backend, timed interleaved (``qad.eval.rollout_bench``)."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError

BACKEND_CHOICES = ("eager", "torch", "torchscript", "onnxruntime", "onnxruntime-int8")


def register_bench(bench) -> None:
    from .common import add_data_args, add_feature_args, nonnegative_int, positive_int

    p = bench.add_parser(
        "rollout",
        help="real-episode steps/s per model and backend (the deployed agent, everything included)",
        description="Greedy episodes of a split through the inference engine, per model and backend, in strict "
        "alternation batch by batch, --repeats passes: steps/s (median, spread), the time per decision split "
        "into text / panorama / navigate / inputs / env, and whether each backend's predictions are the "
        "first backend's, episode by episode. Default: the shipped demo weights (demo-student, demo-teacher) "
        "on the built-in world.",
    )
    p.add_argument(
        "--runs",
        nargs="+",
        default=None,
        metavar="NAME=RUN_DIR",
        help="models to time: run or checkpoint folders, each optionally named (default: demo-student=... "
        "demo-teacher=... of the shipped weights, checked by sha256)",
    )
    add_data_args(p, split="val_unseen", dataset=False)
    add_feature_args(p)
    p.add_argument(
        "--backends",
        nargs="+",
        choices=BACKEND_CHOICES,
        default=["eager", "torch", "onnxruntime"],
        help="backends, the first the one the others' predictions are compared with (default eager torch onnxruntime)",
    )
    p.add_argument("--batch-size", type=positive_int, default=1, help="agents per batch (default 1)")
    p.add_argument("--episodes", type=nonnegative_int, default=0, help="episodes of the split, evenly spread (0: all)")
    p.add_argument("--repeats", type=positive_int, default=3, help="timed passes over the episodes (default 3)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch / onnxruntime threads (default 1)")
    p.add_argument(
        "--clock",
        choices=("cpu", "wall"),
        default="cpu",
        help="cpu: this process's CPU time (default; with --threads 1 only); wall: elapsed time",
    )
    p.add_argument("--out", metavar="JSON", default=None, help="also write the results as JSON")
    p.set_defaults(func=run)


def _shipped_world() -> Path:
    """The built-in world the shipped weights were trained on (their MANIFEST's), under qad's cache."""
    from ..paths import cache_dir, read_json
    from ..shipped import SHIPPED

    manifest = read_json(SHIPPED / "MANIFEST.json")
    world = manifest.get("world") if isinstance(manifest, dict) else None
    root = cache_dir() / "world" / str(world)
    if not world or not (root / "connectivity").is_dir():
        raise ConfigError(
            f"the shipped weights' world {world} is not built under {root.parent} (`qad demo` builds it): give "
            "--data-root"
        )
    return root


def _named_runs(specs) -> dict[str, Path]:
    if specs is None:
        from ..shipped import SHIPPED

        return {"demo-student": SHIPPED / "student", "demo-teacher": SHIPPED / "teacher"}
    runs: dict[str, Path] = {}
    for spec in specs:
        name, _, path = spec.partition("=") if "=" in spec else (Path(spec).name, "", spec)
        if name in runs:
            raise ConfigError(f"--runs: the name {name!r} is given twice (name them NAME=RUN_DIR)")
        runs[name] = Path(path)
    return runs


def run(args) -> int:
    import json

    from ..eval.rollout_bench import bench_rollout, markdown
    from ..paths import atomic_write_text
    from ..train.runs import load_run_model, run_model_and_data

    runs = _named_runs(args.runs)
    if args.out:  # before the benchmark: a bad --out fails first, in one line, and never over what it reads
        from ..train.rundir import check_not_input, check_not_run_input, check_out_file

        check_not_input(args.out, inputs=[args.view_features, args.object_features], roots=[args.data_root])
        check_not_run_input(args.out, runs=runs.values())
        check_out_file(args.out)
    data_root = args.data_root
    if data_root is None and args.runs is None:
        data_root = _shipped_world()
    first, data, cfg = run_model_and_data(
        next(iter(runs.values())), args.split, data_root, None, "cpu", args.view_features, args.object_features
    )
    models = {}
    for i, (name, path) in enumerate(runs.items()):
        model = first if i == 0 else load_run_model(path, None, "cpu")
        if model.config.feat_dim != first.config.feat_dim:
            raise ConfigError(
                f"--runs {path}: reads features of width {model.config.feat_dim}, the first run "
                f"{first.config.feat_dim}: time models of the same data together"
            )
        models[name] = model
    result = bench_rollout(
        models,
        data,
        args.split,
        backends=tuple(args.backends),
        batch_size=args.batch_size,
        repeats=args.repeats,
        episodes=args.episodes or None,
        max_steps=cfg.max_steps,
        threads=args.threads,
        clock=args.clock,
    )
    result["protocol"].update(data_root=str(data_root or ""), runs={n: str(p) for n, p in runs.items()})
    proto = result["protocol"]
    print(
        f"Real episodes of {proto['split']} ({proto['episodes']}), batch {proto['batch_size']}, {proto['threads']} "
        f"thread(s), {proto['clock']} clock, median of {proto['repeats']} interleaved passes; ms per decision.\n"
    )
    print(markdown(result))
    if args.out:
        atomic_write_text(Path(args.out), json.dumps(result, indent=2) + "\n")
    return 0
