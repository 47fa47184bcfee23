"""The agent loop's public logits hook (``qad.agent.rollout.LogitsHook``): research code changes what an agent may
do without patching private code."""

from __future__ import annotations

import torch

from qad.agent.rollout import StepContext, rollout
from qad.env import NavEnv
from qad.models import Navigator, get_config
from qad.models.layers import MASK_VALUE
from qad.train.data import load_data

TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=3, text_init=False)


def test_a_logits_hook_sees_every_step_and_decides_the_actions(tiny_root):
    data = load_data(tiny_root, "r2r", ["train"], progress=False)
    episodes = data.splits["train"]
    env = NavEnv(data.graphs, data.features, max_steps=5)
    torch.manual_seed(0)
    model = Navigator(get_config("student", **TINY, img_feat_dim=data.features.dim)).eval()
    seen: list[StepContext] = []

    def only_stop(outputs, context):
        seen.append(context)
        outputs.fused_logits[:, 1:] = MASK_VALUE

    with torch.no_grad():
        stopped = rollout(model, env, episodes, data.tokenizer, "argmax", logits_hook=only_stop)
    assert len(seen) == len(stopped.steps) == 1 and seen[0].step == 0 and all(seen[0].active)
    assert seen[0].nodes == stopped.steps[0].nodes and len(seen[0].candidates) == len(episodes)
    for ep, traj in zip(episodes, stopped.trajectories):
        assert [t[0] for t in traj["trajectory"]] == [ep.path[0]]  # STOP at the start

    def nearest_neighbour(outputs, context):  # only the first candidate of the current viewpoint, never STOP
        for b, rows in enumerate(context.nodes):
            keep = {rows.index(context.candidates[b][0]) + 1} if context.candidates[b] else {0}
            outputs.fused_logits[b, [k for k in range(outputs.fused_logits.shape[1]) if k not in keep]] = MASK_VALUE

    with torch.no_grad():
        walked = rollout(model, env, episodes, data.tokenizer, "argmax", logits_hook=nearest_neighbour)
    for ep, traj in zip(episodes, walked.trajectories):
        walk = [t[0] for t in traj["trajectory"]]
        graph = data.graphs[ep.scan]
        assert len(walk) > 1 and all(graph.is_edge(a, b) for a, b in zip(walk, walk[1:]))  # walked, never STOP
