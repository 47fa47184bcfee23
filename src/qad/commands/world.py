"""``qad world``: build the built-in synthetic world, or report a data root's statistics."""

from __future__ import annotations

import argparse
import json
import os
import time

from .common import add_data_args, resolve_data_root, seed_int


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "world",
        help="build the built-in world (a synthetic data root) or describe a root",
        description="The built-in world: synthetic houses written in the real data formats.",
    )
    sub = p.add_subparsers(dest="world_command", metavar="ACTION")
    b = sub.add_parser("build", help="generate a world into a folder")
    b.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="folder to write: new, empty, or a previous world build (its WORLD.json), which is replaced "
        "with everything in it; any other existing folder is refused and left as it is",
    )
    b.add_argument("--seed", type=seed_int, default=0, help="random seed (default 0)")
    b.add_argument(
        "--size",
        choices=("small", "full"),
        default="small",
        help="small: 10 houses in seconds; full: 56 houses, R2R-sized (default small)",
    )
    b.add_argument("--no-features", action="store_true", help="skip building the observation features")
    b.set_defaults(func=_build)
    s = sub.add_parser("stats", help="statistics and blind-agent success rates of a data root")
    add_data_args(s, split="val_unseen", dataset=False)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=_stats)
    p.set_defaults(func=lambda args: p.print_help() or 2)


def _build(args: argparse.Namespace) -> int:
    from ..data.world import build_world, read_manifest
    from ..train.rundir import check_out_place

    if not os.path.lexists(args.out):  # under a file, or a name too long: one line before any work
        check_out_place(args.out)
    start = time.time()
    root = build_world(args.out, seed=args.seed, size=args.size, features=not args.no_features)
    manifest = read_manifest(root)
    houses = {split: len(scans) for split, scans in manifest["houses"].items()}
    print(
        f"wrote {root}: {sum(houses.values())} houses ({', '.join(f'{k} {v}' for k, v in houses.items())}), "
        f"{manifest['viewpoints']} viewpoints"
    )
    for dataset, per_split in manifest["paths"].items():
        print(f"  {dataset:8s} paths: " + ", ".join(f"{split} {n}" for split, n in per_split.items()))
    print(f"  features: {'skipped' if args.no_features else 'built'}; {time.time() - start:.1f} s")
    return 0


def _stats(args: argparse.Namespace) -> int:
    from ..data.world.stats import blind_bound, blind_success, world_statistics

    root = resolve_data_root(args.data_root)
    stats = world_statistics(root)
    splits = sorted({key.split("/", 1)[1] for key in stats["episodes"] if "/" in key})
    if splits and args.split not in splits:
        from ..errors import ConfigError

        raise ConfigError(f"--split {args.split}: {root} has no such split (it has {', '.join(splits)})")
    stats["blind"] = {}
    for dataset in ("r2r", "reverie", "rxr", "soon"):
        key = f"{dataset}/{args.split}"
        if key in stats["episodes"]:
            stats["blind"][key] = blind_success(root, dataset, args.split)
    if f"r2r/{args.split}" in stats["episodes"]:
        stats["blind_bound"] = {f"r2r/{args.split}": blind_bound(root, args.split)}
    if args.json:
        print(json.dumps(stats))
        return 0
    print(
        f"{root}: {stats['houses']} houses; viewpoints per house {stats['viewpoints_per_house']}; "
        f"degree {stats['degree']}; edge metres {stats['edge_m']}"
    )
    for key, row in stats["episodes"].items():
        print(
            f"  {key:20s} paths {row['paths']:5d}  nodes {row['nodes'].get('mean')}  "
            f"metres {row['metres'].get('mean')}  words {row['words'].get('mean')}"
        )
    for key, row in stats["blind"].items():
        print(f"  blind SR % {key:20s} " + ", ".join(f"{k} {v}" for k, v in row.items()))
    for key, value in stats.get("blind_bound", {}).items():
        if value is not None:
            print(
                f"  blind bound % {key:17s} {value} (the best stop for an agent that knows the house and how "
                "goals are drawn, not the instruction)"
            )
    return 0
