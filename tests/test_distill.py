"""NTD and policy KL against hand computations; the distillation stage on a tiny root."""

from __future__ import annotations

import math

import pytest
import torch

from qad.models import Navigator, get_config
from qad.train.config import TrainConfig
from qad.train.distill import QueryProjection, ntd_loss, ntd_weights, policy_kl
from qad.train.stages import distill_step_factory, freeze, projection_for
from qad.train.trainer import Trainer, load_data, seed_everything
from test_train import TINY_MODEL


def test_ntd_matches_a_hand_computed_example():
    # two slots, d = 2: slot 0 aligned with the teacher, slot 1 orthogonal to it
    q_t = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])
    q_s = torch.tensor([[[2.0, 0.0], [1.0, 0.0]]])
    sig = lambda x: 1 / (1 + math.exp(-x))
    s0, s1 = 1 - sig(1.0), 1 - sig(0.0)            # cosines 1 and 0
    w = ntd_weights(q_t, q_s)
    assert w[0].tolist() == pytest.approx([s0 / (s0 + s1), s1 / (s0 + s1)], rel=1e-5)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-5)
    assert w[0, 1] > w[0, 0]                          # the poorly aligned slot weighs more
    expected = w[0, 0] * 1.0 + w[0, 1] * (1.0 + 4.0)  # ||(2,0)-(1,0)||^2 = 1, ||(1,0)-(0,2)||^2 = 5
    assert float(ntd_loss(q_t, q_s)[0]) == pytest.approx(float(expected), rel=1e-5)
    uniform = ntd_loss(q_t, q_s, weighting="uniform")
    assert float(uniform[0]) == pytest.approx(3.0, rel=1e-5)


def test_ntd_weights_carry_no_gradient_and_shapes_must_match():
    q_t = torch.randn(3, 4, 8)
    q_s = torch.randn(3, 4, 8, requires_grad=True)
    loss = ntd_loss(q_t, q_s).sum()
    loss.backward()
    w = ntd_weights(q_t, q_s)
    manual = 2 * w.unsqueeze(-1) * (q_s - q_t)       # d/dq_s of sum_k w_k ||q_s - q_t||^2 with w constant
    torch.testing.assert_close(q_s.grad, manual.detach())
    with pytest.raises(Exception, match="QueryProjection"):
        ntd_loss(q_t, torch.randn(3, 4, 6))
    assert QueryProjection(6, 8)(torch.randn(3, 4, 6)).shape == (3, 4, 8)


def test_policy_kl_is_zero_for_identical_policies_and_finite_under_masking():
    logits = torch.randn(4, 6)
    valid = torch.ones(4, 6, dtype=torch.bool)
    valid[1, 3:] = False
    valid[2, 1:] = False                              # a single valid action
    assert torch.allclose(policy_kl(logits, logits, valid), torch.zeros(4), atol=1e-6)
    student = torch.randn(4, 6, requires_grad=True)
    masked_teacher = logits.masked_fill(~valid, float("-inf"))
    kl = policy_kl(masked_teacher, student.masked_fill(~valid, -1e4), valid)
    assert torch.isfinite(kl).all() and (kl >= -1e-6).all()
    assert float(kl[2].detach()) == pytest.approx(0.0, abs=1e-6)
    kl.sum().backward()
    assert torch.isfinite(student.grad).all() and float(student.grad[1, 3:].abs().sum()) == 0.0


def _tiny(width: int, seed: int) -> Navigator:
    torch.manual_seed(seed)
    return Navigator(get_config("student", **{**TINY_MODEL, "hidden_size": width}))


@pytest.mark.parametrize("method", ["ntd", "magic"])
def test_distillation_trains_the_student_and_leaves_the_teacher(tiny_root, tmp_path, method):
    data = load_data(tiny_root, "r2r", ["train", "val_seen", "val_unseen"])
    teacher = freeze(_tiny(32, 1))
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    student = _tiny(16, 2)                            # narrower: NTD goes through a projection
    cfg = TrainConfig(iters=25, batch_size=3, lr=2e-3, warmup_iters=1, val_every=0, log_every=1, max_steps=5,
                      train_alg="imitation", distill_method=method)
    seed_everything(0)
    trainer = Trainer(student, cfg, data, tmp_path / "run", progress=False,
                      extra_modules=projection_for(student, teacher))
    trainer.step_fn = distill_step_factory(teacher)(trainer)
    batch = data.splits["train"][:3]
    first, _ = trainer.step_fn(batch, 0)
    trainer.train()
    last, logs = trainer.step_fn(batch, 0)
    assert float(last.detach()) < float(first.detach())
    for k, v in teacher.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert not teacher.training
    assert all(not p.requires_grad for p in teacher.parameters())
