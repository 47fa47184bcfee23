"""NTD and policy KL against hand computations; the distillation stage on a tiny root."""

from __future__ import annotations

import math

import pytest
import torch

from qad.models import Navigator, get_config
from qad.train.config import TrainConfig
from qad.train.data import load_data
from qad.train.distill import QueryProjection, ntd_loss, ntd_weights, policy_kl
from qad.train.stages import distill_step_factory, freeze, projection_for
from qad.train.trainer import Trainer, seed_everything
from test_train import TINY_MODEL


def test_ntd_matches_a_hand_computed_example():
    # two slots, d = 2: slot 0 aligned with the teacher, slot 1 orthogonal to it
    q_t = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])
    q_s = torch.tensor([[[2.0, 0.0], [1.0, 0.0]]])

    def sig(x):
        return 1 / (1 + math.exp(-x))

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


def _softmax(xs):
    z = [math.exp(x - max(xs)) for x in xs]
    return [v / sum(z) for v in z]


def _kl(p, q):
    return sum(a * math.log(a / b) for a, b in zip(p, q))


# a batch of two: row 0 with its last action masked, row 1 with its first two masked
TEACHER = [[2.0, 1.0, 0.0, 9.0], [7.0, -3.0, 0.5, 1.5]]
STUDENT = [[0.0, 1.0, 3.0, -9.0], [-5.0, 4.0, 2.0, -1.0]]
VALID = [[True, True, True, False], [False, False, True, True]]


def _by_hand(teacher, student, temperature=1.0):
    """KL(pi_T || pi_S) of each row over its valid actions, at ``temperature`` (scaled by T^2), with plain math."""
    out = []
    for t, s, v in zip(teacher, student, VALID):
        p = _softmax([x / temperature for x, ok in zip(t, v) if ok])
        q = _softmax([x / temperature for x, ok in zip(s, v) if ok])
        out.append(temperature ** 2 * _kl(p, q))
    return out


def test_policy_kl_matches_a_hand_computed_example_under_masking():
    valid = torch.tensor(VALID)
    teacher = torch.tensor(TEACHER, requires_grad=True)
    student = torch.tensor(STUDENT, requires_grad=True)
    kl = policy_kl(teacher, student, valid)
    # row 0 by hand: p = softmax(2, 1, 0), q = softmax(0, 1, 3); the masked 9 and -9 take no part
    p, q = _softmax([2.0, 1.0, 0.0]), _softmax([0.0, 1.0, 3.0])
    row0 = p[0] * math.log(p[0] / q[0]) + p[1] * math.log(p[1] / q[1]) + p[2] * math.log(p[2] / q[2])
    assert row0 > 0.5
    assert kl.tolist() == pytest.approx([row0, _by_hand(TEACHER, STUDENT)[1]], rel=1e-5)
    assert float(kl[1].detach()) > 0.5
    # ``active`` zeroes a finished agent's row and leaves the other
    assert policy_kl(teacher, student, valid, active=torch.tensor([False, True])).tolist() == pytest.approx(
        [0.0, float(kl[1].detach())], rel=1e-6)
    kl.sum().backward()
    assert teacher.grad is None                       # the teacher is a fixed target
    # d KL / d student logits = q - p on the valid actions, 0 on the masked ones
    q_full = torch.softmax(torch.tensor(STUDENT).masked_fill(~valid, -1e9), -1)
    p_full = torch.softmax(torch.tensor(TEACHER).masked_fill(~valid, -1e9), -1)
    torch.testing.assert_close(student.grad, (q_full - p_full).masked_fill(~valid, 0.0), atol=1e-5, rtol=1e-4)


def test_policy_kl_runs_from_teacher_to_student_as_the_paper_says():
    # the paper's L_pi = sum_t KL(pi_T || pi_S): the teacher's distribution weighs the log-ratio
    forward = _by_hand(TEACHER, STUDENT)
    reverse = _by_hand(STUDENT, TEACHER)              # KL(pi_S || pi_T)
    for f, r in zip(forward, reverse):
        assert abs(f - r) > 0.1                       # asymmetric enough to tell the two apart
    kl = policy_kl(torch.tensor(TEACHER), torch.tensor(STUDENT), torch.tensor(VALID)).tolist()
    assert kl == pytest.approx(forward, rel=1e-5)
    assert kl != pytest.approx(reverse, rel=1e-2)


def test_policy_kl_temperature_softens_both_and_rescales_by_t_squared():
    valid = torch.tensor(VALID)
    teacher, student = torch.tensor(TEACHER), torch.tensor(STUDENT)
    plain = policy_kl(teacher, student, valid).tolist()
    for temperature in (2.0, 0.5):
        kl = policy_kl(teacher, student, valid, temperature=temperature).tolist()
        assert kl == pytest.approx(_by_hand(TEACHER, STUDENT, temperature), rel=1e-5)
        assert kl != pytest.approx(plain, rel=1e-2)
    # at T = 100 the softened distributions differ only a little: the unscaled KL is tiny, the T^2 one is not
    far = policy_kl(teacher, student, valid, temperature=100.0)
    assert float(far.min()) > 0.1 and float((far / 100.0 ** 2).max()) < 1e-3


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
    first, first_logs = trainer.step_fn(batch, 0)
    trainer.train()
    last, logs = trainer.step_fn(batch, 0)
    assert float(last.detach()) < float(first.detach())
    # the step's loss is the student's own loss plus the logged distillation terms, combined as configured
    for loss, terms in ((first, first_logs), (last, logs)):
        if method == "ntd":     # L = own + w * (alpha * NTD + (1 - alpha) * KL), alpha = 0.5
            assert terms["ntd_teacher"] > 0 and terms["kl_teacher"] > 0
            distill = cfg.distill_alpha * terms["ntd_teacher"] + (1 - cfg.distill_alpha) * terms["kl_teacher"]
        else:
            assert terms["magic_teacher"] > 0
            distill = terms["magic_teacher"]
        assert float(loss.detach()) == pytest.approx(terms["loss_teacher"] + cfg.distill_weight * distill, rel=1e-4)
    if method == "ntd":   # the student's (projected) queries came closer to the teacher's; the untrained
        assert logs["ntd_teacher"] < first_logs["ntd_teacher"]   # teacher's near-uniform policy is no target
    for k, v in teacher.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert not teacher.training
    assert all(not p.requires_grad for p in teacher.parameters())


def test_a_checkpoint_folder_teaches_as_its_run_does_and_a_run_without_best_is_refused(tiny_root, tmp_path):
    """The shipped ``qad/demo_weights/teacher`` is a checkpoint folder, not a run: it teaches; a run's last/ never."""
    import json
    import shutil

    from qad.errors import ConfigError
    from qad.train.runs import distill_student, train

    spec = tmp_path / "tiny.json"
    spec.write_text(get_config("student", **TINY_RULED).to_json())
    recipe = TrainConfig(iters=2, batch_size=3, lr=1e-3, warmup_iters=1, val_every=2, val_max_episodes=2,
                         val_splits=("val_unseen",), log_every=1, train_alg="imitation", max_steps=5)
    train(tmp_path / "teacher", recipe, str(spec), tiny_root, progress=False)
    shutil.copytree(tmp_path / "teacher" / "best", tmp_path / "shipped")
    out = tmp_path / "student"
    distill_student(out, tmp_path / "shipped", str(spec), recipe, data_root=tiny_root, progress=False)
    assert (out / "best" / "model.safetensors").is_file()
    teachers = json.loads((out / "teachers.json").read_text())
    assert {k: teachers[k] for k in ("pretrain", "finetune")} == {"pretrain": str((tmp_path / "shipped").absolute()),
                        "finetune": str((tmp_path / "shipped").absolute())}
    best = tmp_path / "teacher" / "best"             # a run with last/ only: no teacher
    best.unlink() if best.is_symlink() else shutil.rmtree(best)
    with pytest.raises(ConfigError, match="no best/ checkpoint"):
        distill_student(tmp_path / "s2", tmp_path / "teacher", str(spec), recipe, data_root=tiny_root, progress=False)
    assert not (tmp_path / "s2").exists()


TINY_RULED = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
                  num_local_queries=4, num_global_queries=4, text_init=False)
