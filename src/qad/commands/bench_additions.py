"""``qad bench additions``: each addition to the paper against paper mode, at equal budgets (``qad.additions``)."""

from __future__ import annotations

from .common import DATASET_CHOICES, MAX_RESAMPLES, int_between, positive_int, seed_int


def register_bench(bench) -> None:
    p = bench.add_parser(
        "additions",
        help="each addition to the paper against paper mode, at equal budgets, with paired intervals",
        description="Trains teacher-paper-small (paper mode: every addition off), the same preset with one "
        "addition on per run, and teacher-small (all on), with the same recipe (demo-teacher: teacher forcing), "
        "seed, iterations and batch; scores each run's greedy predictions on --eval-split under the official "
        "protocol and compares it with the paper-mode run, paired (the comparison of `qad evaluate --against`: "
        "95% bootstrap intervals over reference paths, sign test). Writes the runs, configs/, preds/, "
        "additions.md and additions.json into --out; finished runs are reused, interrupted ones resumed.",
    )
    p.add_argument("--data-root", metavar="DIR", default=None, help="dataset root (default: the built-in world)")
    p.add_argument("--dataset", choices=DATASET_CHOICES, default="r2r")
    p.add_argument("--out", metavar="DIR", required=True, help="where the runs and the table go")
    p.add_argument("--iters", type=positive_int, required=True, help="training iterations of every run")
    p.add_argument("--batch-size", type=positive_int, default=8, help="batch of every run (default 8)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of every run (default 0)")
    p.add_argument(
        "--additions",
        nargs="+",
        metavar="NAME",
        default=None,
        help="the additions to measure one by one (default: every one that applies to the dataset: "
        "state_scoring slot_dist_bias nqg_attn_residual iqa_self_residual query_norm state_norm, and "
        "obj_text_match on reverie and soon)",
    )
    p.add_argument("--eval-split", metavar="NAME", default="val_unseen", help="split scored (default val_unseen)")
    p.add_argument(
        "--max-episodes", type=positive_int, default=None, help="score the split's first E episodes (default: all)"
    )
    p.add_argument(
        "--val-max-episodes",
        type=positive_int,
        default=None,
        help="episodes of the one validation at the end of each run (default: all of val_unseen)",
    )
    p.add_argument(
        "--resamples",
        type=int_between(1, MAX_RESAMPLES),
        default=2000,
        help=f"bootstrap resamples of the intervals (default 2000, at most {MAX_RESAMPLES})",
    )
    p.add_argument("--progress", action="store_true", help="show the training progress bars")
    p.set_defaults(func=run)


def own_entry(name: str) -> bool:
    """Whether ``name`` is an entry ``qad bench additions`` writes at the top of its ``--out``."""
    from ..additions import ALL, BASELINE, addition_names

    return name in ("configs", "preds", "additions.md", "additions.json", BASELINE, ALL, *addition_names())


def run(args) -> int:
    from ..additions import run_additions
    from ..train.rundir import check_folder_not_input, check_out_folder

    check_folder_not_input(args.out, inputs=[args.data_root])  # before the world is built or any run starts
    check_out_folder(args.out, "additions", layout=own_entry)
    result = run_additions(
        args.data_root,
        args.out,
        args.iters,
        args.batch_size,
        args.seed,
        dataset=args.dataset,
        additions=args.additions,
        eval_split=args.eval_split,
        max_episodes=args.max_episodes,
        val_max_episodes=args.val_max_episodes,
        resamples=args.resamples,
        progress=args.progress,
    )
    print(f"\n{result['header']}\n")
    print(result["markdown"])
    return 0
