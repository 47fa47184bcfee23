"""The inference engine (qad.agent.engine): every backend takes the training loop's eager actions, episode by
episode, with the step inputs it builds incrementally equal to those the loop rebuilds; `qad predict --backend`;
onnxruntime missing is one line; `qad bench rollout`."""

from __future__ import annotations

import json
import sys

import pytest
import torch

from qad import cli
from qad.agent import engine as engine_module
from qad.agent.engine import BACKENDS, Engine, PhaseTimes, greedy_rollout
from qad.agent.rollout import rollout
from qad.env import NavEnv
from qad.eval.rollouts import evaluate_split
from qad.models import Navigator, NavInputs, get_config
from qad.train.data import load_data
from test_train import TINY_MODEL, data  # noqa: F401  (``data`` is a fixture)

EXACT = [b for b in BACKENDS if b != "onnxruntime-int8"]


def walking_model(data, episodes, max_steps: int = 6, **changes) -> Navigator:  # noqa: F811
    """An untrained tiny student that walks (most random ones stop at once): an agent of at least 3 decisions on
    ``episodes`` of ``data``."""
    env = NavEnv(data.graphs, data.features, max_steps=max_steps, objects=data.objects)
    for seed in range(50):
        torch.manual_seed(seed)
        model = Navigator(get_config("student", **{**TINY_MODEL, **changes})).eval()
        with torch.no_grad():
            res = rollout(model, env, episodes, data.tokenizer, mode="argmax")
        if len(res.steps) >= 3 and max(len(t["trajectory"]) for t in res.trajectories) >= 3:
            return model
    raise AssertionError("no seed of 50 gives a walking tiny model")


class Recorder:
    """A navigator that keeps the inputs of every ``navigate`` call."""

    def __init__(self, model):
        self.model, self.config, self.inputs = model, model.config, []

    def parameters(self):
        return self.model.parameters()

    def eval(self):
        return self

    def encode_text(self, *args):
        return self.model.encode_text(*args)

    def encode_panorama(self, *args):
        return self.model.encode_panorama(*args)

    def navigate(self, x, return_attentions=False):
        self.inputs.append(x)
        return self.model.navigate(x)


@pytest.mark.parametrize("capacity", [None, 1])
def test_incremental_inputs_equal_the_rollouts_rebuilt_ones_step_by_step(data, capacity, monkeypatch):  # noqa: F811
    if capacity:  # buffers that must grow at every new node
        monkeypatch.setattr(engine_module, "CAPACITY", capacity)
    episodes = data.splits["train"] + data.splits["val_unseen"]
    model = walking_model(data, episodes)
    env = NavEnv(data.graphs, data.features, max_steps=6)
    ref, got = Recorder(model), Recorder(model)
    with torch.no_grad():
        eager = rollout(ref, env, episodes, data.tokenizer, mode="argmax")
    fast = greedy_rollout(Engine(got, "torch"), env, episodes, data.tokenizer)
    assert len(got.inputs) == len(ref.inputs) == len(eager.steps) >= 3
    assert len({x.gmap_embeds.shape[1] for x in ref.inputs}) >= 2  # the maps grew
    for a, b in zip(ref.inputs, got.inputs):
        for name in NavInputs.__dataclass_fields__:
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and torch.equal(x, y), name
    assert fast.trajectories == eager.trajectories and fast.stop_nodes == eager.stop_nodes


@pytest.mark.parametrize("backend", EXACT)
def test_every_backend_takes_the_eager_actions_per_episode(data, backend, tmp_path):  # noqa: F811
    episodes = data.splits["train"] + data.splits["val_seen"] + data.splits["val_unseen"]
    model = walking_model(data, episodes, max_steps=15)
    engine = Engine(model, backend, threads=1, workdir=tmp_path)
    for split in ("train", "val_unseen"):
        for batch in (1, 4):
            ref = evaluate_split(model, data, split, batch_size=batch, max_steps=15)
            got = evaluate_split(engine, data, split, batch_size=batch, max_steps=15, runner=greedy_rollout)
            assert got[2] == ref[2]  # every episode's trajectory, step by step
            assert got[0] == ref[0] and got[1] == ref[1]  # metrics, per episode and summarised
    assert max(len(p["trajectory"]) for p in ref[2]) >= 3  # the compared agents moved


def test_goal_tasks_ground_the_same_objects(tiny_root):
    reverie = load_data(tiny_root, "reverie", ["val_unseen"])
    episodes = reverie.splits["val_unseen"]
    model = walking_model(reverie, episodes, obj_feat_dim=reverie.objects.dim)
    ref = evaluate_split(model, reverie, "val_unseen", max_steps=6)
    got = evaluate_split(Engine(model, "torch"), reverie, "val_unseen", max_steps=6, runner=greedy_rollout)
    assert got[2] == ref[2] and got[0] == ref[0]
    assert all(p["pred_objid"] is not None for p in got[2]) and "rgs" in got[0]


def test_phase_times_add_up_and_count_the_decisions(data):  # noqa: F811
    episodes = data.splits["train"]
    model = walking_model(data, episodes)
    env = NavEnv(data.graphs, data.features, max_steps=6)
    times = PhaseTimes()
    engine = Engine(model, "torch")
    res = greedy_rollout(engine, env, episodes, data.tokenizer, times=times)
    with torch.no_grad():
        eager = rollout(model, env, episodes, data.tokenizer, mode="argmax")
    assert res.trajectories == eager.trajectories
    assert times.steps == len(eager.steps) and times.episodes == len(episodes)
    assert times.decisions == sum(int(s.active.sum()) for s in eager.steps)
    assert all(v > 0 for v in times.seconds.values()), times.seconds
    with pytest.raises(Exception, match="greedy"):
        greedy_rollout(engine, env, episodes, data.tokenizer, mode="sample")


def _run(tmp_path, tiny_root):
    val = load_data(tiny_root, "r2r", ["val_unseen"])
    model = walking_model(val, val.splits["val_unseen"], max_steps=15)
    run = tmp_path / "run"
    model.save_pretrained(run / "best")
    return run


def test_predict_backends_write_the_eager_predictions(tiny_root, tmp_path, capsys):
    run = _run(tmp_path, tiny_root)
    common = ["predict", "--run", str(run), "--data-root", str(tiny_root), "--split", "val_unseen"]
    preds = {}
    for backend in ("eager", "torch", "torchscript", "onnxruntime"):
        out = tmp_path / f"{backend}.json"
        assert cli.main([*common, "--backend", backend, "--out", str(out)]) == 0
        preds[backend] = json.loads(out.read_text())
    assert len(preds["eager"]) == 9 and max(len(p["trajectory"]) for p in preds["eager"]) >= 3
    for backend, got in preds.items():
        assert got == preds["eager"], backend
    lines = capsys.readouterr().out.splitlines()
    assert len(set(lines)) == 4 and len({line.split(" (")[1] for line in lines}) == 1  # the same SR and SPL
    out = tmp_path / "int8.json"
    assert cli.main([*common, "--backend", "onnxruntime", "--int8", "--out", str(out)]) == 0
    int8 = json.loads(out.read_text())
    assert [p["instr_id"] for p in int8] == [p["instr_id"] for p in preds["eager"]]


def test_predict_refuses_onnxruntime_when_it_is_missing_and_int8_without_it(tiny_root, tmp_path, capsys,
                                                                            monkeypatch):
    run = _run(tmp_path, tiny_root)
    common = ["predict", "--run", str(run), "--data-root", str(tiny_root), "--split", "val_unseen"]
    out = tmp_path / "p.json"
    assert cli.main([*common, "--backend", "torchscript", "--int8", "--out", str(out)]) == 2
    assert "--int8" in capsys.readouterr().err and not out.exists()
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # ``import onnxruntime`` now fails
    for extra in ([], ["--int8"]):
        assert cli.main([*common, "--backend", "onnxruntime", *extra, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "onnxruntime package is not installed" in err[0] and "--backend torch" in err[0]
        assert not out.exists()
    assert cli.main([*common, "--out", str(out)]) == 0  # the torch backend does not need it


def test_bench_rollout_times_every_model_and_backend_on_the_same_episodes(tiny_root, tmp_path, capsys):
    run = _run(tmp_path, tiny_root)
    other = tmp_path / "other"
    torch.manual_seed(1)
    Navigator(get_config("student", **{**TINY_MODEL, "hidden_size": 16})).save_pretrained(other / "best")
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "rollout", "--runs", f"walker={run}", f"small={other}", "--data-root", str(tiny_root),
                     "--backends", "eager", "torch", "onnxruntime", "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    proto, rows = result["protocol"], result["rows"]
    assert proto["episodes"] == 9 and proto["batch_size"] == 1 and proto["clock"] == "cpu" and proto["threads"] == 1
    assert [(r["model"], r["backend"]) for r in rows] == [(m, b) for m in ("walker", "small")
                                                          for b in ("eager", "torch", "onnxruntime")]
    for r in rows:
        assert r["identical"] == 9 and r["identical_to"] == "eager"  # every backend walked eager's paths
        assert r["steps_per_s"] == pytest.approx(1000 / r["ms_per_decision"])
        assert sum(r["phase_ms"].values()) == pytest.approx(r["ms_per_decision"], rel=1e-6)
        assert all(v > 0 for v in r["phase_ms"].values())
    walker = [r for r in rows if r["model"] == "walker"]
    assert len({r["decisions"] for r in walker}) == 1 and walker[0]["decisions"] > 9  # the same decisions, moving
    by = {(r["model"], r["backend"]): r for r in rows}
    ratios = {x["ratio"]: x["median"] for x in result["ratios"]}
    assert ratios["walker: onnxruntime / eager"] == pytest.approx(
        by["walker", "onnxruntime"]["steps_per_s"] / by["walker", "eager"]["steps_per_s"])
    assert ratios["torch: walker / small"] == pytest.approx(
        by["walker", "torch"]["steps_per_s"] / by["small", "torch"]["steps_per_s"])
    assert "| walker | onnxruntime | 1 |" in capsys.readouterr().out
    assert cli.main(["bench", "rollout", "--runs", str(run), "--data-root", str(tiny_root), "--threads", "2"]) == 2
    assert "1 thread" in capsys.readouterr().err
