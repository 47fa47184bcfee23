"""``qad baseline``: write a model-free agent's predictions (shortest, random or stop) for a split."""

from __future__ import annotations

from .common import add_data_args, add_run_args, resolve_data_root


def register(subparsers) -> None:
    from ..eval.baselines import AGENTS

    p = subparsers.add_parser(
        "baseline",
        help="write the predictions of a shortest/random/stop agent",
        description="Write a baseline agent's trajectories in the submission format "
        "(see `qad evaluate`). random: a seeded walk of 3-7 moves; reference: the annotated path; "
        "oracle-random-object: the shortest route plus a random object at the goal.",
    )
    p.add_argument("--agent", required=True, choices=AGENTS, help="which baseline agent")
    add_data_args(p)
    p.add_argument("--out", required=True, metavar="FILE", help="predictions JSON to write")
    add_run_args(p)
    p.set_defaults(func=handler)


GOAL_AGENTS = ("shortest", "oracle-random-object")  # the agents that route to the goal


def handler(args) -> int:
    from ..data.annotations import annotation_file, load_episodes, require_goals
    from ..data.graph import GraphStore
    from ..data.objects import BBoxIndex
    from ..eval.baselines import run_baseline
    from ..eval.evaluator import write_predictions
    from ..train.rundir import check_not_input, check_out_file
    from ..train.runs import require_device
    from ..train.tasks import get_task

    require_device(args.device)  # model-free agents; a device that is not there is named, never taken silently
    root = resolve_data_root(args.data_root)
    check_not_input(args.out, roots=[root])  # never over the annotations it reads
    check_out_file(args.out)
    graphs = GraphStore(root)
    episodes = load_episodes(root, args.dataset, args.split, graphs)
    if args.agent in GOAL_AGENTS:
        require_goals(
            episodes, annotation_file(root, args.dataset, args.split), args.split, f"run the {args.agent} agent"
        )
    objects_at = BBoxIndex(root).object_ids if get_task(args.dataset).grounding else None
    records = run_baseline(args.agent, graphs, episodes, seed=args.seed, objects_at=objects_at)
    write_predictions(args.out, records, args.dataset)
    print(f"wrote {len(records)} {args.agent} predictions to {args.out}")
    return 0
