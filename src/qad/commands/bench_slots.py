"""``qad bench slots``: how many directions a run's navigable query slots carry (qad.eval.slots)."""

from __future__ import annotations

import json

from .common import positive_int


def register_bench(bench) -> None:
    p = bench.add_parser(
        "slots",
        help="query-slot diversity of runs: mean pairwise cosine and effective rank per branch and step",
        description="Greedy rollouts of each run's checkpoint on the first N episodes of a split; at every step, "
        "the mean cosine between different slots of a branch (1: the K slots are one direction) and their "
        "effective rank (K: as many directions as slots).",
    )
    p.add_argument("--run", nargs="+", required=True, metavar="RUN", help="run folders (or checkpoint folders)")
    p.add_argument("--split", default="val_unseen", help="split (default val_unseen)")
    p.add_argument("--episodes", type=positive_int, default=16, help="episodes (default 16)")
    p.add_argument("--data-root", default=None, help="data root (default: the one each run recorded)")
    p.add_argument("--checkpoint", choices=("best", "last"), default=None, help="default best/, else last/")
    p.add_argument("--out", metavar="JSON", default=None, help="also write the reports as JSON")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..eval.slots import slot_lines
    from ..paths import atomic_write_text
    from ..train.runs import slot_report

    if args.out:  # before the rollouts: a bad --out fails first, in one line, and never over what it reads
        from ..train.rundir import check_not_run_input, check_out_file

        check_not_run_input(args.out, runs=args.run, roots=[args.data_root])
        check_out_file(args.out)
    reports = {}
    for run in args.run:
        report = slot_report(run, args.split, args.episodes, args.data_root, args.checkpoint)
        reports[run] = report.to_dict()
        print("\n".join(slot_lines(run, report)), flush=True)
    if args.out:
        atomic_write_text(args.out, json.dumps(reports, indent=1) + "\n")
    return 0
