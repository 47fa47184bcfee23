"""The teacher-output cache of teacher-forced distillation (issue 37): cached outputs equal the online teacher's,
a run with the cache reaches the weights of one without it, a changed teacher or input misses, sizes are checked."""

from __future__ import annotations

import json
import os

import pytest
import torch

from qad.agent.rollout import rollout
from qad.env.env import NavEnv
from qad.errors import ConfigError
from qad.models import Navigator, get_config
from qad.train import teacher_cache as tc
from qad.train.config import TrainConfig
from qad.train.data import load_data
from qad.train.stages import distill_step_factory, freeze, pretrain_modules, pretrain_step_factory, projection_for
from qad.train.trainer import Trainer, seed_everything
from test_train import TINY_MODEL


def _tiny(width: int, seed: int) -> Navigator:
    torch.manual_seed(seed)
    return Navigator(get_config("student", **{**TINY_MODEL, "hidden_size": width}))


@pytest.fixture
def data(tiny_root):
    return load_data(tiny_root, "r2r", ["train", "val_unseen"])


class Counting:
    """Counts a model's ``navigate`` calls (the teacher's forward passes per step)."""

    def __init__(self, model):
        self.calls = 0
        self._navigate = model.navigate
        model.navigate = self

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self._navigate(*args, **kwargs)


def _online_steps(student, teacher, data, episodes, max_steps=5):
    env = NavEnv(data.graphs, data.features, max_steps=max_steps)
    with torch.no_grad():
        res = rollout(student, env, episodes, data.tokenizer, mode="teacher", followers=[teacher])
    return res, [(s.follower_outputs[0], s.active) for s in res.steps]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_cached_teacher_outputs_equal_the_online_ones_on_the_same_episodes(data, dtype):
    teacher, student = freeze(_tiny(32, 1)), _tiny(16, 2).eval()
    episodes = data.splits["train"]
    cache = tc.TeacherCache("k", "memory", dtype)
    for i in range(0, len(episodes), 3):  # filled in batches of 3
        batch = episodes[i : i + 3]
        cache.store_rollout([tc.episode_key(ep) for ep in batch], _online_steps(student, teacher, data, batch)[1])
    assert len(cache) == len(episodes)
    # read back in another batch composition (order, size and so padding differ from the filling batches)
    batch = [episodes[k] for k in (7, 0, 4, 8, 2)]
    res, online = _online_steps(student, teacher, data, batch)
    entries = cache.fetch([tc.episode_key(ep) for ep in batch])
    assert cache.hits == 5 and cache.misses == 0
    tol = dict(atol=1e-5, rtol=1e-5) if dtype == torch.float32 else dict(atol=2e-3, rtol=1e-3)  # fp16's 11 bits
    assert (~online[-1][1]).any()  # paths of 3 and 4 nodes: the last step has finished agents
    for k, (step, (t_out, active)) in enumerate(zip(res.steps, online)):
        cached = tc.TeacherCache.step(entries, k, step.outputs, active, "cpu")
        on = active.nonzero().flatten()
        torch.testing.assert_close(cached.q_local[on], t_out.q_local[on].float(), **tol)
        torch.testing.assert_close(cached.q_global[on], t_out.q_global[on].float(), **tol)
        assert torch.equal(cached.fused_mask[on], t_out.fused_mask[on])
        valid = cached.fused_mask
        torch.testing.assert_close(cached.fused_logits[valid], t_out.fused_logits[valid], atol=1e-5, rtol=1e-5)
        assert not cached.fused_mask[~active].any()  # finished agents: no valid score, zero slots
        assert float(cached.q_local[~active].abs().sum()) == 0.0


def _distill_run(data, tmp_path, name, cache_mode, dtype=torch.float16, train_alg="imitation", iters=9, **opts):
    teacher = freeze(_tiny(32, 1))
    calls = Counting(teacher)
    student = _tiny(16, 2)
    cfg = TrainConfig(**{**dict(iters=iters, batch_size=3, lr=2e-3, warmup_iters=1, val_every=0, log_every=1,
                                max_steps=5, train_alg=train_alg, teacher_cache=cache_mode), **opts})
    seed_everything(0)
    trainer = Trainer(student, cfg, data, tmp_path / name, progress=False,
                      extra_modules=projection_for(student, teacher))
    trainer.step_fn = distill_step_factory(teacher, cache_dtype=dtype)(trainer)
    trainer.train()
    log = [json.loads(line) for line in (tmp_path / name / "log.jsonl").read_text().splitlines()]
    weights = {k: v.clone() for k, v in trainer.trained.state_dict().items()}
    return weights, calls.calls, log


def test_a_distillation_run_with_the_cache_reaches_the_weights_of_one_without(data, tmp_path):
    # 9 episodes, batch 3, 9 iterations: epoch 1 fills the cache online, epochs 2 and 3 read it. Plain SGD: AdamW
    # would scale the float noise (~1e-9) in the gradients of the score biases (softmax-invariant, their gradient is
    # 0 but for rounding) up to steps of the learning rate, whatever the teacher's targets
    sgd = dict(optimizer="sgd", lr=0.05)
    online, online_calls, _ = _distill_run(data, tmp_path, "online", "off", **sgd)
    exact, exact_calls, log32 = _distill_run(data, tmp_path, "fp32", "memory", torch.float32, **sgd)
    half, half_calls, log16 = _distill_run(data, tmp_path, "fp16", "auto", **sgd)
    assert exact_calls < online_calls / 2 and half_calls == exact_calls  # the teacher ran in the first epoch only
    first = log16[0]
    assert first["teacher_cache"] == "memory" and first["teacher_cache_dtype"] == "float16"
    last = [r for r in log16 if "teacher_cache_hits" in r][-1]
    assert last["teacher_cache_misses"] == 9 and last["teacher_cache_hits"] == 18
    assert [r for r in log32 if "loss" in r][-1]["teacher_cache_hits"] == 18
    diff32 = max(float((exact[k] - v).abs().max()) for k, v in online.items())
    diff16 = max(float((half[k] - v).abs().max()) for k, v in online.items())
    # fp32 in memory: the same weights (measured: identical); fp16: its rounding of the targets (measured 8e-6)
    assert diff32 <= 1e-6, diff32
    assert diff16 < 1e-4, diff16
    moved = max(float((online["0." + k] - v).abs().max()) for k, v in _tiny(16, 2).state_dict().items())
    assert moved > 1000 * diff16  # training moved the weights far more than the cache's rounding (measured 0.38)


def test_sampled_rollouts_keep_the_teacher_online(data, tmp_path):
    # DAgger: the teacher-forced rollout reads the cache, the sampled one (student-driven states) never does
    _, online_calls, _ = _distill_run(data, tmp_path, "online", "off", train_alg="dagger", iters=6)
    _, cached_calls, log = _distill_run(data, tmp_path, "cached", "memory", train_alg="dagger", iters=6)
    steps = [r for r in log if "loss" in r]
    assert steps[-1]["teacher_cache_hits"] == 9 and steps[-1]["teacher_cache_misses"] == 9
    assert online_calls > cached_calls > online_calls / 3  # epoch 2 still runs the teacher on the sampled rollouts


def test_distill_pretrain_with_the_cache_reaches_the_weights_of_one_without(data, tmp_path):
    def run(name, mode):
        teacher = freeze(_tiny(32, 1))
        calls = Counting(teacher)
        student = _tiny(16, 2)
        cfg = TrainConfig(iters=12, batch_size=3, lr=2e-3, warmup_iters=1, val_every=0, log_every=1, max_steps=5,
                          teacher_cache=mode)
        seed_everything(0)
        trainer = Trainer(student, cfg, data, tmp_path / name, progress=False,
                          extra_modules=pretrain_modules(student, teacher))
        trainer.step_fn = pretrain_step_factory(teacher, cache_dtype=torch.float32)(trainer)
        trainer.train()
        return trainer.trained.state_dict(), calls.calls, trainer

    online, online_calls, _ = run("online", "off")
    cached, cached_calls, trainer = run("cached", "memory")
    assert cached_calls < online_calls
    for k, v in online.items():
        torch.testing.assert_close(cached[k], v, atol=1e-5, rtol=1e-5)
    log = [json.loads(line) for line in (trainer.out / "log.jsonl").read_text().splitlines()]
    assert log[0]["stage"] == "distill-pretrain" and log[0]["teacher_cache"] == "memory"
    last = [r for r in log if "loss" in r][-1]
    assert last["teacher_cache_hits"] > 0 and last["teacher_cache_hits"] + last["teacher_cache_misses"] == 36


def test_a_changed_teacher_or_input_misses(data, tmp_path):
    teacher = freeze(_tiny(32, 1))
    eps = data.splits["train"]

    def opened(model=teacher, max_steps=5):
        return tc.open_cache("disk", model, data, eps, stage="distill", max_steps=max_steps, autocast="none")

    cache = opened()
    assert cache is not None and cache.mode == "disk" and cache.folder.is_relative_to(tmp_path / "qad_cache")
    student = _tiny(16, 2).eval()
    cache.store_rollout([tc.episode_key(ep) for ep in eps[:3]], _online_steps(student, teacher, data, eps[:3])[1])
    assert len(cache) == 3 and len(opened()) == 3  # the same teacher and inputs find them again, on disk
    same = opened()
    assert same.key == cache.key and all(e is not None for e in same.fetch([tc.episode_key(ep) for ep in eps[:3]]))
    changed = freeze(_tiny(32, 1))
    with torch.no_grad():
        next(changed.parameters()).add_(1e-4)
    other = opened(changed)
    assert other.key != cache.key and len(other) == 0
    assert other.fetch([tc.episode_key(eps[0])]) == [None] and other.misses == 1
    assert opened(max_steps=4).key != cache.key
    features = data.features.path
    stat = features.stat()
    os.utime(features, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # a rebuilt feature file
    assert opened().key != cache.key
    moved = eps[0].__class__(**{**eps[0].__dict__, "instruction": eps[0].instruction + " again"})
    assert tc.episode_key(moved) != tc.episode_key(eps[0])


def test_the_size_is_estimated_up_front_and_refused_in_one_line(data, monkeypatch):
    teacher = freeze(_tiny(32, 1))
    eps = data.splits["train"]
    need = tc.estimate_bytes(teacher.config, eps, data.graphs, 5)
    cache = tc.TeacherCache("k", "memory")
    cache.store_rollout([tc.episode_key(ep) for ep in eps], _online_steps(_tiny(16, 2).eval(), teacher, data, eps)[1])
    stored = sum(t.numel() * t.element_size() for e in cache._mem.values() for t in e.values())
    assert stored <= need < 2 * stored  # an upper bound, not far above what is kept
    monkeypatch.setattr("qad.train.memory.available_bytes", lambda device: need)  # 25% of it: too little
    kw = dict(stage="distill", max_steps=5, autocast="none")
    with pytest.raises(ConfigError, match="teacher cache: 9 episodes need about .* set teacher_cache") as err:
        tc.open_cache("memory", teacher, data, eps, **kw)
    assert "\n" not in str(err.value)
    assert tc.open_cache("auto", teacher, data, eps, **kw).mode == "disk"  # auto falls back to the disk

    class Full:
        free = need

    monkeypatch.setattr(tc.shutil, "disk_usage", lambda path: Full)
    with pytest.raises(ConfigError, match="on disk, .* free at"):
        tc.open_cache("auto", teacher, data, eps, **kw)
    assert tc.open_cache("off", teacher, data, eps, **kw) is None


def test_inputs_drawn_per_iteration_keep_the_teacher_online(data):
    teacher = freeze(_tiny(32, 1))
    assert tc.cache_refusal(data, teacher) is None

    class Mix:  # a FeatureMix draws a feature file per episode at every reset
        path = data.features.path

        def for_episode(self, episode):
            return data.features

    mixed = type(data)(data.root, data.graphs, Mix(), data.tokenizer, data.splits)
    assert "augmentation" in tc.cache_refusal(mixed, teacher)
    assert tc.open_cache("memory", teacher, mixed, data.splits["train"], stage="distill", max_steps=5,
                         autocast="none") is None
    assert "training mode" in tc.cache_refusal(data, _tiny(32, 1).train())
    with pytest.raises(ConfigError, match="teacher_cache"):
        TrainConfig(teacher_cache="sometimes")


def test_bench_train_reports_the_distillation_cost_ratio(tiny_root, tmp_path, capsys):
    from qad.cli import main as qad_main

    out = tmp_path / "cost.json"
    assert qad_main(["bench", "train", "--presets", "student-paper-small", "--teacher", "teacher-paper-small",
                     "--data-root", str(tiny_root), "--batch-size", "3", "--iters", "2", "--warmup", "1",
                     "--repeats", "2", "--train-config", "demo-student", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    (run,) = result["runs"]
    assert result["protocol"]["teacher"] == "teacher-paper-small" and result["protocol"]["repeats"] == 2
    assert run["student"] == "student-paper-small" and run["skipped_steps"] == 0
    assert len(run["seconds"]["plain"]) == len(run["ratio_cached"]["repeats"]) == 2
    for kind in ("cached", "online"):
        r = run[f"ratio_{kind}"]
        ratios = [s / p for s, p in zip(run["seconds"][kind], run["seconds"]["plain"])]  # per repeat
        assert r["repeats"] == ratios and r["min"] == min(ratios) and r["max"] == max(ratios)
        assert r["median"] == pytest.approx(sum(ratios) / 2)
    # warm-up and fill ran the teacher on 3 + 6 episodes; both timed passes read all 6 from the cache
    assert run["teacher_cache_misses"] == 9 and run["teacher_cache_hits"] == 12
    assert "| student-paper-small <- teacher-paper-small | 3 |" in capsys.readouterr().out
