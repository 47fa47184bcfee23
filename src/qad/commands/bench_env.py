"""``qad bench env``: environment throughput (agent-steps per second, no model)."""

from __future__ import annotations


def register_bench(bench) -> None:
    from ..data.geometry import HEADING_RULES
    from .common import add_data_args, add_feature_args, positive_int, seed_int

    p = bench.add_parser(
        "env",
        help="environment agent-steps/s with features in memory (no model)",
        description="Random-walk agents in batches over a split's episodes: reset, observe and "
        "step only, features held in memory. Reports agent-steps per second on one thread.",
    )
    add_data_args(p)
    add_feature_args(p)
    p.add_argument("--batch-size", type=positive_int, default=64)
    p.add_argument("--batches", type=positive_int, default=40, help="batches to run (default 40)")
    p.add_argument("--max-steps", type=positive_int, default=15)
    p.add_argument(
        "--heading-rule",
        choices=HEADING_RULES,
        default="simulator",
        help="where the agent looks after a start and a move (docs/mattersim.md; default simulator)",
    )
    p.add_argument("--seed", type=seed_int, default=0)
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    import random
    import time

    import torch

    from ..data.annotations import load_episodes
    from ..data.feature_builder import resolve_features
    from ..data.features import FeatureStore
    from ..data.graph import GraphStore
    from ..env import NavEnv
    from ..errors import ConfigError
    from .common import resolve_data_root

    torch.set_num_threads(1)
    root = resolve_data_root(args.data_root)
    graphs = GraphStore(root)
    episodes = load_episodes(root, args.dataset, args.split, graphs)
    if not episodes:
        raise ConfigError(f"{args.split}: no episodes")
    features = FeatureStore(resolve_features(root, args.view_features, args.object_features).views)
    env = NavEnv(graphs, features, max_steps=args.max_steps, heading_rule=args.heading_rule)
    rng = random.Random(args.seed)
    steps, t0 = 0, time.perf_counter()
    for k in range(args.batches):
        start = (k * args.batch_size) % len(episodes)
        batch = (episodes[start:] + episodes[:start])[: args.batch_size]
        obs = env.reset(batch)
        while not env.all_done:
            active = sum(not o.done for o in obs)
            obs = env.step(
                [rng.choice(o.candidates).viewpoint if o.candidates and rng.random() > 0.1 else None for o in obs]
            )
            steps += active
    seconds = time.perf_counter() - t0
    result = {
        "agent_steps": steps,
        "seconds": round(seconds, 3),
        "agent_steps_per_s": round(steps / seconds, 1),
        "batch_size": args.batch_size,
        "data_root": str(root),
        "split": args.split,
        "threads": 1,
    }
    print(json.dumps(result))
    return 0
