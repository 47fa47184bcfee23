"""Goal-oriented tasks: object tokens, grounding labels and predictions, REVERIE scoring."""

import json
import math

import pytest
import torch

from qad.agent.rollout import IGNORE, rollout
from qad.env import NavEnv
from qad.eval.rollouts import evaluate_split
from qad.models import Navigator, get_config
from qad.train.data import load_data
from qad.train.losses import grounding_loss
from test_train import TINY_MODEL


def _add_distractor(root, scan: str, vp: str) -> None:
    """A second object (a chair, id 8) boxed from ``vp``, beside whatever the BBox file already holds."""
    path = root / "REVERIE" / "BBox" / f"{scan}_{vp}.json"
    boxes = json.loads(path.read_text())
    boxes[vp]["8"] = {"name": "wooden#chair", "visible_pos": [20], "bbox2d": [[300, 200, 50, 80]]}
    path.write_text(json.dumps(boxes))


def test_reverie_rollout_grounds_objects_and_never_picks_padding(tiny_root):
    for scan, vp in (("scanA", "a2"), ("scanB", "b1")):   # the goals of the two val_unseen paths
        _add_distractor(tiny_root, scan, vp)
    data = load_data(tiny_root, "reverie", ["val_unseen"])
    assert data.objects is not None
    torch.manual_seed(0)
    model = Navigator(get_config("student", **TINY_MODEL, obj_feat_dim=data.objects.dim))
    episodes = data.splits["val_unseen"]
    env = NavEnv(data.graphs, data.features, max_steps=4, objects=data.objects)
    res = rollout(model, env, episodes, data.tokenizer, mode="teacher")
    seen_label = False
    expected = 0.0                                      # the grounding cross-entropy, by hand
    for step in res.steps:
        out = step.outputs
        probs = torch.softmax(out.obj_logits, -1)
        has_obj = out.obj_mask.any(-1)
        # probability only ever on real object tokens
        assert torch.all(probs[has_obj][~out.obj_mask[has_obj]] == 0)
        for b, label in enumerate(step.obj_labels.tolist()):
            if label != IGNORE:
                seen_label = True
                assert bool(out.obj_mask[b, label])
                objects = out.obj_logits[b][out.obj_mask[b]].detach().tolist()
                assert len(objects) == 2                # the target and the chair
                expected += math.log(sum(math.exp(v) for v in objects)) - float(out.obj_logits[b, label].detach())
    assert seen_label                                   # teacher forcing reaches the goal, where the object is
    loss = grounding_loss(res, len(episodes))
    assert expected > 0.1                               # two objects: an untrained scorer is unsure
    assert float(loss.detach()) == pytest.approx(expected / len(episodes), rel=1e-4)
    for traj, ep in zip(res.trajectories, episodes):
        assert traj["pred_objid"] in (ep.obj_id, "8")   # one of the objects the stop node shows


def test_reverie_validation_reports_grounding_metrics(tiny_root):
    data = load_data(tiny_root, "reverie", ["val_unseen"])
    model = Navigator(get_config("student", **TINY_MODEL, obj_feat_dim=data.objects.dim))
    summary, per_episode, preds = evaluate_split(model, data, "val_unseen", max_steps=3)
    assert {"rgs", "rgspl", "sr", "spl"} <= set(summary)
    assert all("pred_objid" in p for p in preds)
    assert len(per_episode) == len(data.splits["val_unseen"])
