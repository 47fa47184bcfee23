"""Goal-oriented tasks: object tokens, grounding labels and predictions, REVERIE scoring."""

import torch

from qad.env import NavEnv
from qad.models import Navigator, get_config
from qad.train.rollout import IGNORE, grounding_loss, rollout
from qad.train.trainer import evaluate_split, load_data
from test_train import TINY_MODEL


def test_reverie_rollout_grounds_objects_and_never_picks_padding(tiny_root):
    data = load_data(tiny_root, "reverie", ["val_unseen"])
    assert data.objects is not None
    torch.manual_seed(0)
    model = Navigator(get_config("student", **TINY_MODEL, obj_feat_dim=data.objects.dim))
    episodes = data.splits["val_unseen"]
    env = NavEnv(data.graphs, data.features, max_steps=4, objects=data.objects)
    res = rollout(model, env, episodes, data.tokenizer, mode="teacher")
    seen_label = False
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
    assert seen_label                                   # teacher forcing reaches the goal, where the object is
    loss = grounding_loss(res, len(episodes))
    assert torch.isfinite(loss) and float(loss.detach()) >= 0      # one object per viewpoint here: CE may be 0
    for traj, ep in zip(res.trajectories, episodes):
        assert traj["pred_objid"] is not None           # the stop node shows the target's boxes


def test_reverie_validation_reports_grounding_metrics(tiny_root):
    data = load_data(tiny_root, "reverie", ["val_unseen"])
    model = Navigator(get_config("student", **TINY_MODEL, obj_feat_dim=data.objects.dim))
    summary, per_episode, preds = evaluate_split(model, data, "val_unseen", max_steps=3)
    assert {"rgs", "rgspl", "sr", "spl"} <= set(summary)
    assert all("pred_objid" in p for p in preds)
    assert len(per_episode) == len(data.splits["val_unseen"])
