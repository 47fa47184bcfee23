"""Training: pretraining labels, DAgger labels, the loss going down, exact resume, 2-process training."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from qad.agent.rollout import encode_instructions, rollout
from qad.env import NavEnv
from qad.errors import ConfigError
from qad.models import Navigator, get_config
from qad.train.config import TrainConfig
from qad.train.data import load_data
from qad.train.losses import finetune_modes, imitation_loss, progress_labels
from qad.train.optim import WarmupLinearDecay
from qad.train.pretrain import PrefixStates, mask_tokens
from qad.train.trainer import Trainer, seed_everything

TINY_MODEL = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
                  num_local_queries=4, num_global_queries=4, text_init=False)


def tiny_model(**changes) -> Navigator:
    torch.manual_seed(0)
    return Navigator(get_config("student", **{**TINY_MODEL, **changes}))


@pytest.fixture
def data(tiny_root):
    return load_data(tiny_root, "r2r", ["train", "val_seen", "val_unseen"])


def test_prefix_states_give_sap_labels_of_the_reference_path(data):
    model = tiny_model().eval()
    episodes = data.splits["train"][6:9]                     # path a0 a1 a2 a3, three instructions
    graph = data.graphs["scanA"]
    ids, mask = encode_instructions(episodes, data.tokenizer, "cpu")
    states = PrefixStates(NavEnv(data.graphs, data.features))
    with torch.no_grad():
        out, inputs, g_lab, l_lab = states(model, episodes, [0, 2, 3], model.encode_text(ids, mask), mask)
    env = states.env
    # at t=0 the agent is at a0: the label is a1, a candidate of a0 and a map node
    assert env.agents[0].node == graph.idx("a0") and env.agents[1].node == graph.idx("a2")
    assert int(g_lab[2]) == 0 and int(l_lab[2]) == 0         # t=3 is the goal: STOP
    assert int(l_lab[0]) >= 1 and int(l_lab[1]) >= 1
    assert out.fused_mask[0, int(g_lab[0])] and out.fused_mask[1, int(g_lab[1])]
    # the labelled map row of episode 1 is a3, the node after a2 on the path
    cand_rows = inputs.cand_gmap_idx[1, int(l_lab[1]) - 1]
    assert int(cand_rows) == int(g_lab[1])


def test_mask_tokens_masks_real_tokens_only(data):
    ids, mask = encode_instructions(data.splits["train"][:3], data.tokenizer, "cpu")
    masked, labels = mask_tokens(ids, mask, data.tokenizer, 0.15, torch.Generator().manual_seed(0))
    chosen = labels != -100
    assert chosen.any(dim=1).all()                            # at least one per row
    assert not chosen[:, 0].any()                             # never [CLS]
    assert not (chosen & ~mask).any()
    assert torch.equal(labels[chosen], ids[chosen])
    assert torch.equal(masked[~chosen], ids[~chosen])


def test_dagger_labels_follow_the_shortest_path_rule(data):
    model = tiny_model()
    env = NavEnv(data.graphs, data.features, max_steps=6)
    episodes = data.splits["train"]
    res = rollout(model, env, episodes, data.tokenizer, mode="sample", generator=torch.Generator().manual_seed(3))
    checked = 0
    for step in res.steps:
        for b, ep in enumerate(episodes):
            label = int(step.labels[b])
            if not bool(step.active[b]) or label < 0:
                continue
            g = data.graphs[ep.scan]
            cur, goal = step.current[b], g.idx(ep.path[-1])
            if cur == goal:
                assert label == 0
                continue
            assert label > 0 and bool(step.outputs.fused_mask[b, label])
            frontier = [n for k, n in enumerate(step.nodes[b], 1) if bool(step.outputs.fused_mask[b, k])]
            cost = {n: g.dist[cur, n] + g.dist[n, goal] for n in frontier}   # the evaluator's shortest-path distances
            assert cost[step.nodes[b][label - 1]] == pytest.approx(min(cost.values()))
            checked += 1
    assert checked >= len(episodes)


def test_progress_labels_run_from_zero_at_the_start_to_one_at_the_goal(data):
    episodes = data.splits["train"][6:9]                     # path a0 a1 a2 a3
    graph = data.graphs["scanA"]
    res = rollout(tiny_model().eval(), NavEnv(data.graphs, data.features, max_steps=6), episodes, data.tokenizer,
                  mode="teacher")
    goal, start = graph.idx("a3"), graph.idx("a0")
    for step in res.steps:
        for b in range(len(episodes)):
            if bool(step.active[b]):
                want = 1 - graph.dist[step.current[b], goal] / graph.dist[start, goal]
                assert float(progress_labels(res, step)[b]) == pytest.approx(want), (step.current[b], b)
    along = [float(progress_labels(res, step)[0]) for step in res.steps if bool(step.active[0])]
    assert len(along) == 4 and along[0] == 0.0 and along[-1] == pytest.approx(1.0) and along == sorted(along)


def test_the_progress_monitor_learns_and_joins_the_loss(data, tmp_path):
    from qad.train.losses import progress_loss

    seed_everything(0)
    model = tiny_model(dropout=0.0, feat_dropout=0.0)
    trainer = Trainer(model, _config(iters=30, progress_weight=1.0), data, tmp_path / "run", progress=False)
    monitor = trainer.extra_modules["progress"]
    batch = data.splits["train"][:6]
    with torch.no_grad():
        res = rollout(model.eval(), trainer.env, batch, data.tokenizer, "teacher")
        before, plain = float(progress_loss(res, monitor, 6)), float(imitation_loss(res, 6))
        loss, logs = trainer.finetune_step(batch, 0)
    assert float(loss) == pytest.approx(plain + before, rel=1e-4)   # teacher forcing + 1.0 x progress
    assert logs["loss_teacher"] == pytest.approx(plain, rel=1e-4) and logs["progress_teacher"] == pytest.approx(before)
    trainer.train()
    with torch.no_grad():
        after = float(progress_loss(rollout(model.eval(), trainer.env, batch, data.tokenizer, "teacher"), monitor, 6))
    assert after < 0.5 * before
    with pytest.raises(ConfigError, match="progress"):
        Trainer(tiny_model(interaction="dense", cross_layers=1), _config(progress_weight=1.0), data,
                tmp_path / "dense", progress=False)


def _walks(data, max_steps: int = 6, **kwargs):
    """Rollouts of the untrained tiny model on the training split: ``(episodes, result, walks)``."""
    model = tiny_model().eval()
    episodes = data.splits["train"]
    if kwargs.get("mode", "sample") == "sample":
        kwargs.setdefault("generator", torch.Generator().manual_seed(3))
    result = rollout(model, NavEnv(data.graphs, data.features, max_steps=max_steps), episodes, data.tokenizer,
                     **{"mode": "sample", **kwargs})
    return episodes, result, [[t[0] for t in traj["trajectory"]] for traj in result.trajectories]


def test_greedy_dagger_acts_like_inference_and_still_gets_labels(data):
    _, greedy, walks = _walks(data, temperature=0.0)
    _, _, inference = _walks(data, mode="argmax")
    # the same moves as inference until inference's end-of-episode fallback walk
    for walk, inferred in zip(walks, inference):
        assert inferred[: len(walk)] == walk
    assert any(int(label) >= 0 for step in greedy.steps for label in step.labels)
    assert _walks(data, temperature=50.0)[2] != walks


def test_dagger_beta_one_walks_the_expert_and_zero_is_plain_sampling(data):
    episodes, expert_result, expert = _walks(data, max_steps=10, expert_prob=1.0)
    for ep, walk, stop in zip(episodes, expert, expert_result.stop_nodes):
        graph = data.graphs[ep.scan]
        # the expert's every move, and its STOP: exactly a shortest path from the start to the goal
        assert walk == graph.path(ep.path[0], ep.goals[0]), ep.instr_id
        assert stop == ep.goals[0]
    # beta = 0: every move is the agent's own sample, re-drawn here from the recorded step scores with
    # a generator of the same seed (an expert move taken, or a draw spent elsewhere, breaks the match)
    episodes, plain, plain_walks = _walks(data, max_steps=10, expert_prob=0.0)
    gen = torch.Generator().manual_seed(3)
    for t, step in enumerate(plain.steps):
        draws = torch.multinomial(torch.softmax(step.outputs.fused_logits.float(), -1), 1, generator=gen)
        following = plain.steps[t + 1].current if t + 1 < len(plain.steps) else None
        for b, k in enumerate(draws.squeeze(1).tolist()):
            if not bool(step.active[b]) or following is None:
                continue
            assert following[b] == (step.current[b] if k == 0 else step.nodes[b][k - 1]), (t, b)
    assert len(plain.steps) > 1 and any(len(w) > 1 for w in plain_walks)
    assert plain_walks != expert


def test_expert_label_cost_is_minimal(tiny_root):
    from qad.data.graph import GraphStore
    from qad.env.expert import spl_expert_action

    graphs = GraphStore(tiny_root)
    g = graphs["scanA"]
    data_ep = load_data(tiny_root, "r2r", ["train"]).splits["train"][0]    # a0 -> a2
    frontier = [g.idx("a2"), g.idx("a4")]
    target = spl_expert_action(g, data_ep, g.idx("a1"), frontier)
    goal = g.idx("a2")
    costs = {n: g.dist[g.idx("a1"), n] + g.dist[n, goal] for n in frontier}
    assert target == min(costs, key=costs.get) == g.idx("a2")


def _config(**kw) -> TrainConfig:
    base = dict(iters=30, batch_size=3, lr=1e-3, warmup_iters=2, val_every=0, log_every=1, train_alg="imitation",
                max_steps=6)
    base.update(kw)
    return TrainConfig(**base)


def test_a_few_iterations_lower_the_loss(data, tmp_path):
    seed_everything(0)
    model = tiny_model(dropout=0.0, feat_dropout=0.0)
    trainer = Trainer(model, _config(iters=40), data, tmp_path / "run", progress=False)
    batch = data.splits["train"][:3]
    with torch.no_grad():
        before = float(imitation_loss(rollout(model.eval(), trainer.env, batch, data.tokenizer, "teacher"), 3))
    trainer.train()
    with torch.no_grad():
        after = float(imitation_loss(rollout(model.eval(), trainer.env, batch, data.tokenizer, "teacher"), 3))
    assert after < 0.5 * before
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["iter"] == 40 and "loss" in log[-1]


def test_train_config_names_a_recipe_or_a_file_and_keeps_the_task_defaults(tmp_path):
    import argparse

    from qad.commands.train import train_config_from_args
    from qad.train.config import TRAIN_PRESETS, train_options

    for name, options in TRAIN_PRESETS.items():
        assert TrainConfig.from_dict(options, name).to_dict().items() >= {
            k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}.items()
    assert train_options("cpu-ema") == {**train_options("cpu"), "ema_decay": 0.999}
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"lr": 3e-4}))
    args = argparse.Namespace(out=str(tmp_path / "run"), resume=False, train_config=str(recipe), dataset="rxr",
                              iters=7, seed=1, batch_size=None, lr=None, val_every=None, val_max_episodes=None,
                              time_budget=None, alg=None, blind=False, tasks=None)
    cfg = train_config_from_args(args)
    assert (cfg.lr, cfg.iters, cfg.max_steps) == (3e-4, 7, 28)        # RxR's longer episodes survive a file
    args.train_config, args.dataset = "cpu", "reverie"
    cfg = train_config_from_args(args)
    assert cfg.lr == 5e-4 and cfg.amp_cpu and set(cfg.pretrain_tasks) == {"mlm", "sap", "og"}
    recipe.write_text(json.dumps({"lr": 3e-4, "lr_decay": 2}))
    with pytest.raises(ConfigError, match=r"recipe\.json.*lr_decay"):
        train_options(str(recipe))
    recipe.write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"recipe\.json"):
        train_options(str(recipe))
    with pytest.raises(ConfigError, match="neither a preset"):
        train_options("cpu-fast")


def test_a_spread_validation_subset_visits_every_house():
    from qad.eval.rollouts import validation_episodes

    episodes = [(house, k) for house in "abcd" for k in range(30)]          # grouped by house, as the splits are
    assert {h for h, _ in validation_episodes(episodes, 12, "prefix")} == {"a"}   # the first 12: one house
    spread = validation_episodes(episodes, 12, "spread")
    assert len(spread) == len(set(spread)) == 12 and {h for h, _ in spread} == set("abcd")
    assert validation_episodes(episodes, 12) == spread and TrainConfig().val_subset == "spread"   # the default
    assert validation_episodes(episodes, 12, "spread") == spread            # deterministic
    assert validation_episodes(episodes, None, "spread") == episodes == validation_episodes(episodes, 500)
    with pytest.raises(ConfigError, match="val_subset"):
        validation_episodes(episodes, 12, "random")
    with pytest.raises(ConfigError, match="val_subset"):
        TrainConfig.from_dict({"val_subset": "random"})


def test_dagger_warm_starts_with_teacher_forcing_then_samples():
    cfg = _config(train_alg="dagger", imitation_iters=2, ml_weight=0.2)
    assert finetune_modes(cfg, 0) == finetune_modes(cfg, 1) == [("teacher", 1.0)]
    assert finetune_modes(cfg, 2) == [("teacher", 0.2), ("sample", 1.0)]
    assert finetune_modes(_config(train_alg="dagger", ml_weight=0.0), 0) == [("sample", 1.0)]


def test_cpu_bfloat16_autocast_trains(data, tmp_path):
    seed_everything(0)
    trainer = Trainer(tiny_model(), _config(iters=2, amp_cpu=True, train_alg="dagger"), data, tmp_path / "run",
                      progress=False)
    with trainer._autocast():
        loss, logs = trainer.finetune_step(data.splits["train"][:3], 0)
    assert torch.isfinite(loss) and {"loss_teacher", "loss_sample"} <= set(logs)
    trainer.train()
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())


def test_auto_cpu_autocast_without_native_bfloat16_is_fp32_unprobed_and_saved_resolved(data, tmp_path, monkeypatch):
    import qad.train.trainer as trainer_module

    monkeypatch.setattr(trainer_module, "cpu_has_bf16", lambda: False)
    trainer = Trainer(tiny_model(), _config(amp_cpu="auto"), data, tmp_path / "run", progress=False)
    assert trainer.cfg.amp_cpu is False and trainer.amp_probe is None
    assert json.loads((tmp_path / "run" / "train_config.json").read_text())["amp_cpu"] is False
    with pytest.raises(ConfigError, match="amp_cpu"):
        TrainConfig.from_dict({"amp_cpu": "yes"})


def test_the_autocast_probe_chooses_bfloat16_only_when_faster_beyond_its_noise(data, tmp_path):
    from qad.train.trainer import probe_cpu_autocast

    trainer = Trainer(tiny_model(), _config(), data, tmp_path / "run", progress=False)
    for bf16_cost, chosen in ((0.5, True), (0.97, False), (1.3, False)):
        now = [0.0]

        def step(batch, it, bf16_cost=bf16_cost, now=now):  # a step of 1 s in FP32, bf16_cost s under autocast
            now[0] += bf16_cost if torch.is_autocast_enabled("cpu") else 1.0
            return torch.zeros(()), {}

        trainer.step_fn = step
        probe = probe_cpu_autocast(trainer, clock=lambda now=now: now[0])
        assert probe["bf16"] is chosen, (bf16_cost, probe)
        assert probe["fp32_s"] == 1.0 and probe["bf16_s"] == bf16_cost and probe["repeats"] == 3


def test_auto_cpu_autocast_on_a_bfloat16_cpu_probes_the_model_and_leaves_no_trace(data, tmp_path, monkeypatch):
    import qad.train.trainer as trainer_module

    monkeypatch.setattr(trainer_module, "cpu_has_bf16", lambda: True)
    seed_everything(0)
    probed = Trainer(tiny_model(), _config(iters=3, amp_cpu="auto"), data, tmp_path / "probed", progress=False)
    probe = probed.amp_probe
    assert probe is not None and probe["fp32_s"] > 0 and probe["bf16_s"] > 0 and probe["episodes"] == 3
    assert probed.cfg.amp_cpu is probe["bf16"]
    assert json.loads((tmp_path / "probed" / "train_config.json").read_text())["amp_cpu"] is probe["bf16"]
    probed.train()
    seed_everything(0)
    plain = Trainer(tiny_model(), _config(iters=3, amp_cpu=probe["bf16"]), data, tmp_path / "plain", progress=False)
    assert plain.amp_probe is None
    plain.train()
    for (name, a), (_, b) in zip(probed.model.state_dict().items(), plain.model.state_dict().items()):
        assert torch.equal(a, b), name                        # the probe changed no weight, gradient or random state


def test_a_fitted_schedule_refits_to_the_recent_pace_and_resumes(data, tmp_path):
    cfg = _config(iters=50, time_budget_s=60.0, fit_schedule=True)
    trainer = Trainer(tiny_model(), cfg, data, tmp_path / "run", progress=False)
    assert trainer.total_iters == 50
    factor = trainer.scheduler.lr_lambdas[0]
    before = factor(20)
    trainer.iter = 20                                   # as if 20 iterations had taken 30 of the 60 seconds
    trainer._fit_schedule(elapsed=30.0, window_s=30.0, window_iters=20)
    assert trainer.total_iters == 40
    assert factor(20) == pytest.approx(before) and factor(30) == pytest.approx(before / 2)   # no jump, then linear
    assert factor(39) > 0 and factor(40) == 0 and factor(5) == WarmupLinearDecay(2, 50)(5)  # the past unchanged
    trainer.iter = 30                                   # the next 10 took 20 s: 10 s left buy 5 more, not 10
    at_30 = factor(30)
    trainer._fit_schedule(elapsed=50.0, window_s=20.0, window_iters=10)
    assert trainer.total_iters == 35
    assert factor(30) == pytest.approx(at_30) and factor(34) > 0 and factor(35) == 0
    trainer.save("last")
    resumed = Trainer(Navigator.from_pretrained(tmp_path / "run" / "last"), cfg, data, tmp_path / "run",
                      progress=False, resume=True)
    assert (resumed.iter, resumed.total_iters) == (30, 35)
    assert resumed.scheduler.lr_lambdas[0](32) == pytest.approx(factor(32))
    fast = Trainer(tiny_model(), cfg, data, tmp_path / "fast", progress=False)
    fast.iter = 20
    fast._fit_schedule(elapsed=10.0, window_s=10.0, window_iters=20)   # the budget buys more than --iters: keep --iters
    assert fast.total_iters == 50
    fast._fit_schedule(elapsed=20.0, window_s=10.0, window_iters=1)    # then it slows: shorten
    assert fast.total_iters == 24


def test_a_fitted_run_ends_at_zero_learning_rate_inside_its_budget(data, tmp_path, monkeypatch):
    import types

    import qad.train.trainer as trainer_module

    clock = {"now": 0.0}

    def tick() -> float:                                # every clock reading is one more second
        clock["now"] += 1.0
        return clock["now"]

    monkeypatch.setattr(trainer_module, "time", types.SimpleNamespace(time=tick))
    cfg = _config(iters=400, time_budget_s=40.0, fit_schedule=True, val_every=4, val_max_episodes=1, log_every=1)
    Trainer(tiny_model(), cfg, data, tmp_path / "run", progress=False).train()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    fitted = [r["fitted_schedule_iters"] for r in log if "fitted_schedule_iters" in r]
    assert len(fitted) >= 2 and all(4 < f < 400 for f in fitted)     # refitted at every validation
    losses = [r for r in log if "loss" in r]
    assert losses[-1]["iter"] == fitted[-1] and losses[-1]["lr"] == 0.0
    assert not any("stopped" in r for r in log)
    assert json.loads((tmp_path / "run" / "last" / "trainer_state.json").read_text())["iter"] == fitted[-1]


class _Interrupted(Exception):
    pass


@pytest.mark.parametrize("options", [{}, {"ema_decay": 0.9}, {"progress_weight": 1.0}])
def test_resume_reaches_the_same_weights(data, tmp_path, options):
    cfg = _config(iters=6, checkpoint_every=3, train_alg="dagger", val_every=3, val_max_episodes=2, **options)

    seed_everything(0)
    full = Trainer(tiny_model(), cfg, data, tmp_path / "full", progress=False)
    full.train()

    seed_everything(0)
    part = Trainer(tiny_model(), cfg, data, tmp_path / "part", progress=False)
    inner = part.step_fn

    def dying(batch, it):
        if it == 4:
            raise _Interrupted
        return inner(batch, it)

    part.step_fn = dying
    with pytest.raises(_Interrupted):
        part.train()
    assert _moments(tmp_path / "part" / "last")            # an unfinished run keeps what resuming needs
    seed_everything(123)                       # resume must not depend on the process's RNG state
    resumed = Trainer(Navigator.from_pretrained(tmp_path / "part" / "last"), cfg, data, tmp_path / "part",
                      progress=False, resume=True)
    assert resumed.iter == 3
    resumed.train()
    a = load_file(str(tmp_path / "full" / "last" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "last" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(torch.cat([p.flatten() for p in full.extra_modules.parameters()] or [torch.zeros(0)]),
                       torch.cat([p.flatten() for p in resumed.extra_modules.parameters()] or [torch.zeros(0)]))
    for name in ("best/model.safetensors", "best/trainer_state.json"):   # validated on the same (averaged) weights
        assert (tmp_path / "full" / name).read_bytes() == (tmp_path / "part" / name).read_bytes(), name
    # nothing resumes from best/ or a finished last/: they leave the optimizer's moments out
    for run in ("full", "part"):
        assert not _moments(tmp_path / run / "best") and not _moments(tmp_path / run / "last")


def _moments(checkpoint) -> list[str]:
    return [k for k in load_file(str(checkpoint / "optimizer.safetensors")) if k.startswith("state.")]


def test_weight_average_is_what_validation_sees_and_best_keeps(data, tmp_path):
    cfg = _config(iters=4, val_every=4, val_max_episodes=2, ema_decay=0.5)
    seed_everything(0)
    trainer = Trainer(tiny_model(), cfg, data, tmp_path / "run", progress=False)
    shadows = []
    update = trainer.ema.update

    def recording(step):
        before = {k: v.clone() for k, v in trainer.ema.shadow.items()}
        update(step)
        shadows.append((before, {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}, step))

    trainer.ema.update = recording
    trainer.train()
    before, weights, step = shadows[-1]
    decay = min(0.5, (1 + step) / (10 + step))
    best = load_file(str(tmp_path / "run" / "best" / "model.safetensors"))
    last = load_file(str(tmp_path / "run" / "last" / "model.safetensors"))
    own = trainer.model.state_dict()
    name = next(k for k in best if k.endswith("weight") and best[k].ndim == 2)
    assert torch.allclose(best[name], decay * before[name] + (1 - decay) * weights[name], atol=1e-6)
    assert not torch.equal(best[name], last[name])            # the average, not the trained weights
    assert torch.equal(last[name], own[name])                 # validation gave the trained weights back
    assert (tmp_path / "run" / "best" / "model.safetensors").stat().st_ino != \
        (tmp_path / "run" / "last" / "model.safetensors").stat().st_ino


def test_a_finished_run_shares_the_best_weights_file(data, tmp_path):
    cfg = _config(iters=2, val_every=2, val_max_episodes=2)
    Trainer(tiny_model(), cfg, data, tmp_path / "run", progress=False).train()
    best, last = tmp_path / "run" / "best", tmp_path / "run" / "last"
    assert json.loads((best / "trainer_state.json").read_text())["iter"] == 2
    assert (best / "model.safetensors").stat().st_ino == (last / "model.safetensors").stat().st_ino
    assert Navigator.from_pretrained(last).config == Navigator.from_pretrained(best).config


def _cli_train(args, env, nproc=1):
    cmd = [sys.executable, "-m", "qad"] if nproc == 1 else \
        [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "--master_port=29533", "-m", "qad"]
    return subprocess.run(cmd + args, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_two_processes_train_the_same_model_as_one(tiny_root, tmp_path):
    model_cfg = tmp_path / "tiny.json"
    # without the bilinear state scores: they amplify the float rounding of a split batch (3 SGD steps at
    # lr 0.05 differ by up to 3e-5); the gradient averaging under test is the same for every head
    model_cfg.write_text(get_config("student", **TINY_MODEL, dropout=0.0, feat_dropout=0.0,
                                    state_scoring=False).to_json())
    train_cfg = tmp_path / "train.json"
    # SGD: AdamW would turn float-rounding differences of near-zero gradients into full-size steps
    _config(iters=3, batch_size=4, val_every=3, val_max_episodes=3, optimizer="sgd", lr=0.05).save(train_cfg)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    runs = {}
    for nproc in (1, 2):
        out = tmp_path / f"run{nproc}"
        proc = _cli_train(["train", "--data-root", str(tiny_root), "--config", str(model_cfg), "--train-config",
                           str(train_cfg), "--iters", "3", "--out", str(out), "--no-progress"], env, nproc)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs[nproc] = load_file(str(out / "last" / "model.safetensors"))
    from qad.train.runs import model_config

    seed_everything(0)                                   # the CLI's initial weights
    start = Navigator(model_config(str(model_cfg))).state_dict()
    moved = sum(float((v - start[k]).pow(2).sum()) for k, v in runs[1].items()) ** 0.5
    assert moved > 1e-3
    for k, v in runs[1].items():
        torch.testing.assert_close(runs[2][k], v, rtol=1e-4, atol=1e-6, msg=lambda m, k=k: f"{k}: {m}")


def test_patience_stops_at_the_plateau_and_a_resume_stops_there_too(data, tmp_path, monkeypatch):
    import qad.train.trainer as trainer_module

    scores = iter([30.0, 40.0, 35.0, 39.0, 20.0, 50.0, 60.0])   # best at the 2nd validation, then 2 without gain

    def fake_evaluate_split(model, data, split, **kwargs):
        sr = next(scores)
        return {"sr": sr, "spl": sr}, None, []

    monkeypatch.setattr(trainer_module, "evaluate_split", fake_evaluate_split)
    cfg = _config(iters=40, val_every=2, patience=2, val_splits=("val_unseen",))
    trainer = Trainer(tiny_model(), cfg, data, tmp_path / "run", progress=False)
    out = trainer.train()
    assert out["iter"] == 8 and out["best"]["iter"] == 4          # validations at 2, 4 (best), 6, 8: stop
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert log[-1] == {"iter": 8, "stopped": "plateau", "best_iter": 4}
    resumed = Trainer(Navigator.from_pretrained(tmp_path / "run" / "last"), cfg, data, tmp_path / "run",
                      progress=False, resume=True)
    assert resumed.train()["iter"] == 8                             # no step taken, no validation drawn
    assert next(scores) == 20.0
    no_patience = Trainer(tiny_model(), _config(iters=4, val_every=2, val_splits=("val_unseen",)), data,
                          tmp_path / "plain", progress=False)
    assert no_patience.train()["iter"] == 4


def test_the_patience_flag_is_saved_and_a_resume_keeps_it(tiny_root, tmp_path):
    from qad.cli import main

    config = tmp_path / "model.json"
    config.write_text(get_config("student", **TINY_MODEL).to_json())
    out = tmp_path / "run"
    common = ["--data-root", str(tiny_root), "--config", str(config), "--iters", "2", "--val-every", "1",
              "--batch-size", "2", "--no-progress", "--out", str(out)]
    assert main(["train", *common, "--patience", "3"]) == 0
    assert json.loads((out / "train_config.json").read_text())["patience"] == 3
    assert main(["train", "--resume", "--patience", "3", "--out", str(out), "--no-progress"]) == 0  # the saved value


def test_run_json_records_what_the_autocast_probe_measured(tiny_root, tmp_path, monkeypatch):
    import qad.train.trainer as trainer_module
    from qad.train.runs import train

    measured = {"fp32_s": 0.2, "bf16_s": 0.1, "spread": 0.01, "episodes": 3, "repeats": 3, "bf16": True}
    monkeypatch.setattr(trainer_module, "cpu_has_bf16", lambda: True)
    monkeypatch.setattr(trainer_module, "probe_cpu_autocast", lambda trainer: dict(measured))
    spec = tmp_path / "tiny.json"
    spec.write_text(get_config("student", **TINY_MODEL).to_json())
    out = tmp_path / "run"
    train(out, _config(iters=1, amp_cpu="auto"), str(spec), tiny_root, progress=False)
    assert json.loads((out / "run.json").read_text())["amp_probe"] == measured
    assert json.loads((out / "train_config.json").read_text())["amp_cpu"] is True
