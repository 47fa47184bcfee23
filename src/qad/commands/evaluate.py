"""``qad evaluate``: score a submission file on a split and print the metric table."""

from __future__ import annotations

import json
import sys

from ..errors import ConfigError
from .common import MAX_RESAMPLES, add_data_args, int_between, resolve_data_root


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="score a predictions file (submission format) on a split",
        description="Score [{instr_id, trajectory: [[vp, heading, elevation], ...]}] "
        "(also [vp] steps, DUET's viewpoint segments, REVERIE's predObjId / pred_objid and "
        "SOON's {path, obj_heading, obj_elevation}) against a split: TL NE SR OSR SPL nDTW "
        "sDTW CLS (+ RGS RGSPL on REVERIE/SOON). Definitions: docs/metrics.md.",
    )
    add_data_args(p)
    p.add_argument("--preds", required=True, metavar="FILE", help="predictions JSON in the submission format")
    p.add_argument("--out", metavar="JSON", default=None, help="write the summary and per-episode scores here")
    p.add_argument(
        "--protocol",
        choices=("official", "duet"),
        default="official",
        help="official (default): each dataset's own evaluator (R2R eval.py, REVERIE eval_release.py, "
        "SOON's eval.py, dtw.py for nDTW/sDTW); duet: DUET's variant, SPL/RGSPL weighted by the reference "
        "path's length and sDTW = SR x nDTW (docs/metrics.md)",
    )
    p.add_argument(
        "--only-present",
        action="store_true",
        help="score only the episodes that have a prediction (default: all are required)",
    )
    p.add_argument(
        "--against",
        metavar="FILE",
        default=None,
        help="a second predictions file of the same episodes: print the paired difference of --preds "
        "minus it, with 95%% bootstrap intervals over reference paths and sign tests",
    )
    p.add_argument(
        "--resamples",
        type=int_between(1, MAX_RESAMPLES),
        default=2000,
        help=f"bootstrap resamples for --against (default 2000, at most {MAX_RESAMPLES})",
    )
    p.set_defaults(func=handler)


def format_table(summary: dict) -> str:
    """Two aligned lines: metric names and values (rates x100, lengths in metres)."""
    from ..eval.metrics import GROUNDING_KEYS, LABELS, NAV_KEYS

    keys = [k for k in NAV_KEYS + GROUNDING_KEYS if k in summary]
    head = " ".join(f"{LABELS[k]:>7}" for k in keys)
    values = " ".join(f"{summary[k]:7.2f}" for k in keys)
    return f"{head}\n{values}"


def format_outcomes(outcomes: dict) -> str:
    """Percent of episodes per outcome; percent that leave the reference at each of its decisions."""
    from ..eval.metrics import OUTCOMES

    kinds = ", ".join(f"{kind} {outcomes[kind]:.1f}" for kind in OUTCOMES)
    steps = "  ".join(f"{t + 1}: {rate:.1f} ({n})" for t, (n, rate) in enumerate(outcomes["departures"]) if n)
    ways = ", ".join(f"{kind} {value:.1f}" for kind, value in outcomes["departure_kinds"].items())
    return (
        f"outcomes (% of episodes): {kinds}\n"
        f"departures from the reference at decision t (% of the episodes that reached it): {steps}\n"
        f"first departure (% of episodes): {ways}"
    )


def _steps(predictions: dict) -> dict:
    """What a prediction file says per episode, without the file it came from."""
    return {k: (p.trajectory, p.pred_objid, p.obj_direction) for k, p in predictions.items()}


def handler(args) -> int:
    from ..data.annotations import annotation_file, load_episodes, require_goals
    from ..data.graph import GraphStore
    from ..eval.evaluator import evaluate, load_predictions
    from ..paths import atomic_write_text
    from ..train.rundir import same_path

    if args.against and same_path(args.preds, args.against):
        raise ConfigError(
            f"--against {args.against}: is the --preds file {args.preds} itself; a paired comparison of one "
            "file with itself is no comparison: give another agent's predictions"
        )
    root = resolve_data_root(args.data_root)
    if args.out:  # before any work: never over its own inputs, and writable
        from ..train.rundir import check_not_input, check_out_file

        check_not_input(args.out, inputs=[args.preds, args.against], roots=[root])
        check_out_file(args.out)
    graphs = GraphStore(root)
    predictions = load_predictions(args.preds)
    against = load_predictions(args.against) if args.against else None  # read before any score is printed
    if against is not None and _steps(against) == _steps(predictions):
        print(
            f"qad: warning: --against {args.against} holds the same predictions as --preds {args.preds}: every "
            "paired difference is 0",
            file=sys.stderr,
        )
    episodes = load_episodes(root, args.dataset, args.split, graphs)
    require_goals(episodes, annotation_file(root, args.dataset, args.split), args.split)
    result = evaluate(graphs, episodes, predictions, only_present=args.only_present, protocol=args.protocol)
    # the second file scored before any line: one it cannot score is refused before the first's table is printed
    other = None if against is None else evaluate(graphs, episodes, against, args.only_present, args.protocol)
    if other is not None:  # before, a mismatch was refused by the comparison, after the first file's table
        ids, theirs = ([e["instr_id"] for e in r["per_episode"]] for r in (result, other))
        if set(ids) != set(theirs):
            raise ConfigError(
                f"--against {args.against}: scores {len(theirs)} episodes and --preds {args.preds} {len(ids)}, "
                f"{len(set(ids) ^ set(theirs))} of them in one file only (--only-present scores what each holds): "
                "a paired comparison needs the same episodes in both"
            )
    for line in result["warnings"]:
        print(f"qad: warning: {line}", file=sys.stderr)
    print(f"{args.dataset} {args.split}: {result['summary']['num_episodes']} episodes, {args.protocol} protocol")
    print(format_table(result["summary"]))
    print(format_outcomes(result["outcomes"]))
    if other is not None:
        from ..eval.compare import format_comparison, paired_comparison, path_groups

        result["against"] = {
            "preds": args.against,
            "summary": other["summary"],
            "comparison": paired_comparison(
                result["per_episode"],
                other["per_episode"],
                path_groups(episodes, result["per_episode"]),
                resamples=args.resamples,
            ),
        }
        print(f"\n{args.preds} minus {args.against}:")
        print(format_comparison(result["against"]["comparison"], "preds", "against"))
    if args.out:
        atomic_write_text(args.out, json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    return 0
