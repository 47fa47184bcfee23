"""``qad viz``: pictures of a run — trajectories, training curves, the accuracy–efficiency chart."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, DataError
from .common import add_data_args, positive_int, resolve_data_root


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "viz",
        help="draw trajectories, training curves or the trade-off chart",
        description="Pictures (PNG, or SVG/PDF by the --out suffix).",
    )
    sub = p.add_subparsers(dest="viz_command", metavar="PICTURE", parser_class=type(p))
    sub.required = True

    t = sub.add_parser("trajectory", help="top-down view of predicted and ground-truth routes of one episode")
    add_data_args(t)
    t.add_argument(
        "--preds",
        action="append",
        required=True,
        metavar="FILE",
        help="predictions in the submission format; repeat to compare several",
    )
    t.add_argument(
        "--label",
        action="append",
        default=None,
        metavar="NAME",
        help="a name per --preds, in order (default: the file stems)",
    )
    t.add_argument("--instr-id", required=True, metavar="ID", help="the episode to draw, e.g. 4332_0")
    t.add_argument("--all-floors", action="store_true", help="draw every floor, not only those the routes visit")
    t.add_argument("--out", required=True, metavar="FILE", help="picture to write")
    t.set_defaults(func=trajectory_handler)

    e = sub.add_parser(
        "episode",
        help="an HTML page stepping through one episode's decisions",
        description="Run a model greedily on one episode and write a self-contained HTML viewer: "
        "a step slider over its decisions with the map, the candidates' fused/local/"
        "global scores, the instruction's attention and (with --student) the "
        "teacher/student query-slot similarity.",
    )
    add_data_args(e)
    e.add_argument("--run", required=True, metavar="RUN", help="run (or checkpoint) folder of the model that drives")
    e.add_argument("--student", default=None, metavar="RUN2", help="a second model scored on the same states")
    e.add_argument("--instr-id", required=True, metavar="ID", help="the episode, e.g. 4332_0")
    e.add_argument("--out", required=True, metavar="FILE", help="HTML page to write (.html)")
    e.set_defaults(func=episode_handler)

    c = sub.add_parser("curves", help="training curves from a JSONL log (one dict with 'iter' per line)")
    c.add_argument("--log", required=True, metavar="FILE", help="the JSONL log")
    c.add_argument("--keys", nargs="+", default=None, metavar="KEY", help="only these metrics")
    c.add_argument("--out", required=True, metavar="FILE", help="picture to write")
    c.set_defaults(func=curves_handler)

    g = sub.add_parser(
        "learning",
        help="validation curves of several runs against iterations and training minutes, with their plateaus",
    )
    g.add_argument("--run", action="append", required=True, metavar="LABEL=RUN", help="a run folder; repeat")
    g.add_argument("--metric", default="val_unseen/sr", help="the metric drawn (default val_unseen/sr)")
    g.add_argument(
        "--select",
        nargs="+",
        default=["val_unseen/spl", "val_unseen/sr"],
        metavar="KEY",
        help="the keys that choose the best validation, compared in order (default: best/'s, SPL then SR)",
    )
    g.add_argument("--patience", type=positive_int, default=3, help="validations without gain that make a plateau")
    g.add_argument("--out", required=True, metavar="FILE", help="picture to write")
    g.set_defaults(func=learning_handler)

    r = sub.add_parser(
        "tradeoff",
        help="SR vs GFLOPs bubble chart from merged efficiency + evaluation JSON",
        description='Reads {"models": {NAME: {"gflops", "params"}}, "results": {NAME: {"sr", ...}}} '
        "(see qad.viz.charts.load_rows).",
    )
    r.add_argument("--results", required=True, metavar="FILE", help="the merged JSON")
    r.add_argument("--title", default=None, help="chart title")
    r.add_argument("--out", required=True, metavar="FILE", help="picture to write")
    r.set_defaults(func=tradeoff_handler)


def trajectory_handler(args) -> int:
    from ..data.annotations import annotation_file, load_episodes
    from ..data.graph import GraphStore
    from ..eval.evaluator import check_trajectory, load_predictions
    from ..eval.metrics import GOAL_SET_DATASETS, SUCCESS_DISTANCE
    from ..train.rundir import check_not_input, check_out_file
    from ..viz import picture_format
    from ..viz.trajectory import plot_trajectory

    root = resolve_data_root(args.data_root)
    check_not_input(args.out, inputs=args.preds, roots=[root])  # never over a prediction file or the root's data
    picture_format(args.out)
    check_out_file(args.out)
    labels = args.label or [Path(p).stem for p in args.preds]
    if len(labels) != len(args.preds):
        raise ConfigError(f"{len(labels)} --label for {len(args.preds)} --preds; give one per file or none")
    if len(set(labels)) != len(labels):
        raise ConfigError("--label names (or prediction file stems) must be distinct; pass --label")
    graphs = GraphStore(root)
    episodes = {ep.instr_id: ep for ep in load_episodes(root, args.dataset, args.split, graphs)}
    episode = episodes.get(args.instr_id)
    if episode is None:
        raise DataError(
            annotation_file(root, args.dataset, args.split), "no such episode in this split", record=args.instr_id
        )
    graph = graphs[episode.scan]
    paths = {}
    for label, pred_file in zip(labels, args.preds):
        pred = load_predictions(pred_file).get(args.instr_id)
        if pred is None:
            raise DataError(pred_file, "no prediction for this episode", record=args.instr_id)
        check_trajectory(graph, episode, pred)
        paths[label] = pred.viewpoints
    title = f"{args.dataset} {args.split} {episode.instr_id} (scan {episode.scan})"
    out = plot_trajectory(
        graph,
        paths,
        args.out,
        reference=episode.path if episode.has_goal else None,
        instruction=episode.instruction,
        goals=episode.goals,
        title=title,
        all_floors=args.all_floors,
        success_radius=None if episode.dataset in GOAL_SET_DATASETS else SUCCESS_DISTANCE,
    )
    print(f"wrote {out}")
    return 0


def episode_handler(args) -> int:
    from ..train.rundir import check_not_run_input, check_out_file, same_path
    from ..viz.episode import episode_record_from_runs, write_episode_html

    root = resolve_data_root(args.data_root)
    if args.student is not None and same_path(args.student, args.run):
        raise ConfigError(f"--student {args.student}: is the --run itself; name the student run to compare with")
    check_not_run_input(args.out, runs=[args.run, args.student], roots=[root])  # never over what it reads
    if Path(args.out).suffix.lower() not in (".html", ".htm"):
        raise ConfigError(f"--out {args.out}: the episode viewer is an HTML page; name a .html file")
    check_out_file(args.out)
    record = episode_record_from_runs(
        args.run, root, args.split, args.instr_id, student_run=args.student, dataset=args.dataset
    )
    out = write_episode_html(record, args.out)
    print(f"wrote {out} ({len(record['steps'])} decisions)")
    return 0


def curves_handler(args) -> int:
    from ..train.rundir import check_not_input, check_out_file
    from ..viz import picture_format
    from ..viz.charts import plot_curves

    check_not_input(args.out, inputs=[args.log])
    picture_format(args.out)
    check_out_file(args.out)
    print(f"wrote {plot_curves(args.log, args.out, keys=args.keys)}")
    return 0


def learning_handler(args) -> int:
    from ..train.curves import learning_curve, plateau, run_logs
    from ..train.rundir import check_not_input, check_out_file
    from ..viz import picture_format
    from ..viz.charts import plot_learning_curves

    runs: dict[str, str] = {}
    for item in args.run:
        label, sep, run = item.partition("=")
        if not sep or not label or not run:
            raise ConfigError(f"--run {item!r}: give LABEL=RUN_DIR")
        if label in runs:  # before, the later run replaced the earlier one without a word
            raise ConfigError(f"--run {item!r}: the label {label!r} is given twice (to {runs[label]} too); one each")
        runs[label] = run
    check_not_input(args.out, inputs=[log for run in runs.values() for log in run_logs(run)])
    picture_format(args.out)
    check_out_file(args.out)
    curves = {label: learning_curve(run) for label, run in runs.items()}
    tops = {}
    for label, curve in curves.items():  # every run checked before any line: a refusal prints no result
        tops[label] = plateau(curve, tuple(args.select), args.patience, source=f"--run {label}={runs[label]}")
        plateau(curve, (args.metric,), args.patience, source=f"--run {label}={runs[label]} (--metric)")
    for label, top in tops.items():
        state = "plateau" if top.reached else f"no plateau yet ({top.validations_after} validations after the best)"
        print(
            f"{label}: best {args.metric} {top.values.get(args.metric, float('nan')):.2f} at iteration {top.iter} "
            f"({top.seconds / 60:.1f} training minutes); {state}"
        )
    print(f"wrote {plot_learning_curves(curves, args.out, args.metric, tops)}")
    return 0


def tradeoff_handler(args) -> int:
    from ..train.rundir import check_not_input, check_out_file
    from ..viz import picture_format
    from ..viz.charts import load_rows, plot_tradeoff

    check_not_input(args.out, inputs=[args.results])
    picture_format(args.out)
    check_out_file(args.out)
    print(f"wrote {plot_tradeoff(load_rows(args.results), args.out, title=args.title)}")
    return 0
