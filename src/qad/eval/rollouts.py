"""Rollout evaluation: greedy rollouts of a navigator on (a subset of) a split, scored by ``qad.eval.metrics``.
Light at import (the training options read ``VAL_SUBSETS``); torch and the agent load with the first rollout."""

from __future__ import annotations

from ..errors import ConfigError

VAL_SUBSETS = ("prefix", "spread")


def check_val_subset(how: str) -> str:
    if how not in VAL_SUBSETS:
        raise ConfigError(f"val_subset {how!r}: one of {', '.join(VAL_SUBSETS)}")
    return how


def validation_episodes(episodes: list, n: int | None, how: str = "spread") -> list:
    """``n`` of a split's episodes: its first ``n`` ("prefix"), or ``n`` evenly spaced over the whole split
    ("spread": every house of a split whose episodes are grouped by house)."""
    check_val_subset(how)
    if not n or n >= len(episodes):
        return list(episodes)
    if how == "prefix":
        return list(episodes[:n])
    return [episodes[i * len(episodes) // n] for i in range(n)]


def evaluate_split(
    model,
    data,
    split: str,
    batch_size: int = 16,
    max_steps: int = 15,
    max_episodes: int | None = None,
    rank: int = 0,
    world: int = 1,
    subset: str = "spread",
    logits_hook=None,
    runner=None,
):
    """Greedy rollouts on a split (or ``max_episodes`` of it, see ``validation_episodes``); returns
    (summary, per_episode, predictions) gathered over ranks; ``logits_hook``: see ``agent.rollout.LogitsHook``.
    ``data``: a ``qad.train.data.Data`` (graphs,
    features, objects, tokenizer, splits). ``runner``: what runs a batch instead of ``agent.rollout.rollout`` (same
    signature; e.g. ``agent.engine.greedy_rollout`` with an ``Engine`` as ``model``)."""
    import torch

    from ..agent.envs import env_for
    from ..agent.rollout import rollout
    from ..distributed import gather_lists, shard
    from .metrics import score_episode, summarize

    run = rollout if runner is None else runner

    episodes = validation_episodes(data.splits[split], max_episodes, subset)
    mine = shard(episodes, rank, world)
    was_training = model.training
    model.eval()
    env = env_for(data, max_steps, model)
    preds, scores = [], []
    with torch.no_grad():
        for start in range(0, len(mine), batch_size):
            batch = mine[start : start + batch_size]
            res = run(model, env, batch, data.tokenizer, mode="argmax", logits_hook=logits_hook)
            for ep, traj in zip(batch, res.trajectories):
                preds.append(traj)
                if ep.has_goal:
                    direction = (traj["obj_heading"], traj["obj_elevation"]) if "obj_heading" in traj else None
                    s = score_episode(
                        data.graphs[ep.scan],
                        ep,
                        [t[0] for t in traj["trajectory"]],
                        pred_objid=traj.get("pred_objid"),
                        obj_direction=direction,
                    )
                    scores.append(dict(s, instr_id=ep.instr_id))
    model.train(was_training)
    preds, scores = gather_lists(preds), gather_lists(scores)
    summary = summarize(scores) if scores else {}
    return summary, scores, preds
