"""ONNX export: onnxruntime against PyTorch on recorded rollout inputs, the ONNX-driven agent, INT8,
``qad export onnx`` and ``qad bench efficiency --backend onnxruntime``."""

from __future__ import annotations

import json

import onnx
import pytest
import torch

from qad import cli
from qad.agent.rollout import rollout
from qad.env import NavEnv
from qad.errors import DataError
from qad.eval.rollouts import evaluate_split
from qad.export.onnx import SIDECAR, OnnxNavigator, export_onnx, quantize_int8
from qad.models import Navigator, NavOutputs, get_config
from qad.models import config as config_module
from qad.models.protocol import make_protocol_inputs
from test_train import TINY_MODEL, data, tiny_model  # noqa: F401  (``data`` is a fixture)

TOL = 1e-4


class Recorder:
    """Drives ``rollout`` with ``model`` and keeps every call: (method, args, output)."""

    def __init__(self, model):
        self.model = model
        self.config = model.config
        self.calls = []

    def parameters(self):
        return self.model.parameters()

    def _call(self, method, *args):
        out = getattr(self.model, method)(*args)
        self.calls.append((method, args, out))
        return out

    def encode_text(self, *args):
        return self._call("encode_text", *args)

    def encode_panorama(self, *args):
        return self._call("encode_panorama", *args)

    def navigate(self, x, return_attentions=False):
        assert not return_attentions
        return self._call("navigate", x)


def assert_same(ref, got, names=None):
    """Float tensors within TOL, bool/int tensors equal; ``names`` selects NavOutputs fields."""
    pairs = [(n, getattr(ref, n), getattr(got, n)) for n in names] if names else [("tensor", ref, got)]
    for name, r, g in pairs:
        assert r.shape == g.shape, name
        if r.dtype.is_floating_point:
            assert float((r - g).abs().max()) <= TOL, name
        else:
            assert r.dtype == g.dtype and torch.equal(r, g), name


def test_onnx_matches_pytorch_on_recorded_rollout_inputs_and_drives_the_same_agent(data, tmp_path):  # noqa: F811
    episodes = data.splits["train"] + data.splits["val_seen"] + data.splits["val_unseen"]
    env = NavEnv(data.graphs, data.features, max_steps=6)
    for seed in range(50):          # an untrained agent that walks (most random ones stop at once)
        torch.manual_seed(seed)
        model = Navigator(get_config("student", **TINY_MODEL)).eval()
        with torch.no_grad():
            walks = rollout(model, env, episodes, data.tokenizer, mode="argmax").trajectories
        if max(len(t["trajectory"]) for t in walks) >= 3:
            break
    onnx_nav = OnnxNavigator(export_onnx(model, tmp_path / "onnx"))
    assert set(onnx_nav.nav_outputs) >= {"fused_logits", "fused_mask", "global_logits", "local_logits",
                                         "obj_logits", "obj_mask", "q_local", "q_global"}
    recorder = Recorder(model)
    with torch.no_grad():
        ref = rollout(recorder, env, episodes, data.tokenizer, mode="argmax")
        got = rollout(onnx_nav, env, episodes, data.tokenizer, mode="argmax")

    methods = [c[0] for c in recorder.calls]
    assert methods.count("encode_text") == 1 and methods.count("navigate") == len(ref.steps) >= 3
    txt_mask = recorder.calls[0][1][1]
    assert not txt_mask.all()                                  # instructions of several lengths: padding
    sizes = set()
    with torch.no_grad():
        for method, args, out in recorder.calls:
            if method == "navigate":
                assert_same(out, onnx_nav.navigate(args[0]), onnx_nav.nav_outputs)
                sizes.add((args[0].view_embeds.shape[0], args[0].gmap_embeds.shape[1]))
            else:
                assert_same(out, getattr(onnx_nav, method)(*args))
    assert len(sizes) >= 2                                     # the map grew: the node axis is dynamic
    # the ONNX agent walked exactly the PyTorch agent's paths, and they go somewhere
    assert got.trajectories == ref.trajectories and got.stop_nodes == ref.stop_nodes
    assert max(len(t["trajectory"]) for t in ref.trajectories) >= 3


@pytest.mark.parametrize("variant", [dict(interaction="dense", cross_layers=1, obj_feat_dim=8), dict(use_nqg=False)])
def test_other_variants_export_with_dynamic_axes(variant, tmp_path):
    model = tiny_model(**variant).eval()
    onnx_nav = OnnxNavigator(export_onnx(model, tmp_path / "onnx"))
    assert "q_local" not in onnx_nav.nav_outputs               # these variants have no per-branch queries
    x = make_protocol_inputs(model.config, batch=1, txt_len=7, n_cand=1, n_visited=1, seed=3)
    x.nav_types[:, -3:] = 2                                    # object tokens (their own projection if any)
    with torch.no_grad():
        txt, views = model.encode_text(x.txt_ids, x.txt_mask), model.encode_panorama(
            x.view_feats, x.view_loc, x.nav_types, x.view_mask)
        out = onnx_nav.navigate(x.nav_inputs(txt, views))
        assert_same(model.navigate(x.nav_inputs(txt, views)), out, onnx_nav.nav_outputs)
    assert isinstance(out, NavOutputs) and out.q_local is None and out.fused_logits.shape == (1, 3)


def test_int8_navigator_runs_an_episode(data, tmp_path):  # noqa: F811
    from test_engine import walking_model

    model = walking_model(data, data.splits["train"][:3] + data.splits["val_unseen"])
    fp32_dir = export_onnx(model, tmp_path / "onnx")
    int8_dir = quantize_int8(fp32_dir)
    assert int8_dir == tmp_path / "onnx_int8"
    meta = json.loads((int8_dir / SIDECAR).read_text())
    assert meta["precision"] == "int8" and meta["config"] == model.config.to_dict()
    for graph in ("panorama", "navigate"):
        proto = onnx.load(str(int8_dir / f"{graph}.onnx")).graph
        weights = {t.name for t in proto.initializer}
        assert any(n.op_type == "MatMulInteger" for n in proto.node)
        # every weight product is int8; float MatMuls left are the attention products of activations
        assert not [n for n in proto.node if n.op_type == "MatMul" and weights & set(n.input)]
    assert (int8_dir / "text.onnx").stat().st_size < 0.5 * (fp32_dir / "text.onnx").stat().st_size
    int8 = OnnxNavigator(int8_dir)
    assert int8.precision == "int8"
    episodes = data.splits["train"][:3]
    env = NavEnv(data.graphs, data.features, max_steps=6)
    with torch.no_grad():
        res = rollout(int8, env, episodes, data.tokenizer, mode="argmax")
        ref = rollout(model, env, episodes, data.tokenizer, mode="argmax")
    # the INT8 agent walks (an agent that stops at once fails here) and takes the FP32 agent's actions: at this
    # size quantisation moves scores by < 0.05 (below), far less than the gaps between this agent's choices
    assert len(res.trajectories) == 3 and len(res.steps) == len(ref.steps) >= 3
    assert max(len(t["trajectory"]) for t in res.trajectories) >= 3
    assert res.trajectories == ref.trajectories
    for ep, traj in zip(episodes, res.trajectories):
        graph = data.graphs[ep.scan]
        path = [vp for vp, _, _ in traj["trajectory"]]
        assert path[0] == ep.path[0]
        assert all(a == b or graph.is_edge(a, b) for a, b in zip(path, path[1:]))   # one edge per move
    # the evaluator drives it too (eval()/train(False) are no-ops): SR of a split, as for a Navigator
    summary, _, preds = evaluate_split(int8, data, "val_unseen", max_steps=6)
    episodes = data.splits["val_unseen"]
    assert [p["instr_id"] for p in preds] == [ep.instr_id for ep in episodes]
    for ep, p in zip(episodes, preds):                 # the walks it scored are the INT8 agent's own
        path = [vp for vp, _, _ in p["trajectory"]]
        assert path[0] == ep.path[0] and all(a == b or data.graphs[ep.scan].is_edge(a, b)
                                             for a, b in zip(path, path[1:]))
    # its SR is the share of those walks that end within 3 m of the goal, worked out here from the graph
    assert max(len(p["trajectory"]) for p in preds) >= 2                  # it moves on val_unseen too
    ends = [data.graphs[ep.scan].distance(p["trajectory"][-1][0], ep.goals[0]) for ep, p in zip(episodes, preds)]
    assert summary["num_episodes"] == len(episodes)
    assert summary["sr"] == pytest.approx(100.0 * sum(d < 3.0 for d in ends) / len(ends))
    assert summary["ne"] == pytest.approx(sum(ends) / len(ends), rel=1e-5)
    # quantised, not identical, yet close to the FP32 scores on the first step's inputs
    fp32 = OnnxNavigator(fp32_dir)
    with torch.no_grad():
        x = make_protocol_inputs(model.config, batch=2)
        views = fp32.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask)
        txt = fp32.encode_text(x.txt_ids, x.txt_mask)
        a, b = fp32.navigate(x.nav_inputs(txt, views)), int8.navigate(x.nav_inputs(txt, views))
    diff = (a.fused_logits - b.fused_logits)[a.fused_mask].abs().max()
    assert 0 < float(diff) < 0.05


def test_export_command_exports_a_run_directory(tmp_path, capsys):
    model = tiny_model().eval()
    run = tmp_path / "run"
    model.save_pretrained(run / "best")
    out = tmp_path / "deploy"
    assert cli.main(["export", "onnx", "--run", str(run), "--out", str(out), "--int8"]) == 0
    meta = json.loads((out / SIDECAR).read_text())
    assert meta["config"] == model.config.to_dict() and meta["opset"] == 17 and meta["precision"] == "fp32"
    assert meta["source"] == str(run / "best") and meta["max_abs_diff"] <= TOL
    assert meta["graphs"]["text"]["inputs"] == ["txt_ids", "txt_mask"]
    assert meta["graphs"]["panorama"]["outputs"] == ["view_embeds"]
    assert meta["graphs"]["navigate"]["dynamic_axes"]["gmap_dists"] == {"0": "batch", "1": "nodes", "2": "nodes"}
    for graph in meta["graphs"].values():
        proto = onnx.load(str(out / graph["file"])).graph
        assert [i.name for i in proto.input] == graph["inputs"]
        assert [o.name for o in proto.output] == graph["outputs"]
    assert (tmp_path / "deploy_int8" / SIDECAR).exists()
    onnx_nav = OnnxNavigator(out)
    x = make_protocol_inputs(model.config, batch=1)
    with torch.no_grad():
        txt = model.encode_text(x.txt_ids, x.txt_mask)
        assert_same(txt, onnx_nav.encode_text(x.txt_ids, x.txt_mask))
        views = model.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask)
        assert_same(model.navigate(x.nav_inputs(txt, views)), onnx_nav.navigate(x.nav_inputs(txt, views)),
                    onnx_nav.nav_outputs)
    assert "exported" in capsys.readouterr().out


def test_export_command_rejects_bad_input(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert cli.main(["export", "onnx", "--run", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no checkpoint" in capsys.readouterr().err and not (tmp_path / "o").exists()
    tiny_model().save_pretrained(tmp_path / "run" / "best")
    other = tmp_path / "precious"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    assert cli.main(["export", "onnx", "--run", str(tmp_path / "run"), "--out", str(other)]) == 2
    assert "not a qad ONNX export" in capsys.readouterr().err
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]     # no temporary left behind
    with pytest.raises(DataError, match="onnx_export.json"):
        OnnxNavigator(other)


def test_bench_onnxruntime_backend_times_fp32_and_int8_next_to_torch(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(config_module.PRESETS, "tiny", dict(config_module.PRESETS["student"], **TINY_MODEL))
    out = tmp_path / "eff.json"
    assert cli.main(["bench", "efficiency", "--presets", "tiny", "--backend", "onnxruntime", "--repeats", "3",
                     "--warmup", "1", "--threads", "1", "--clock", "cpu", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["protocol"]["backend"] == "onnxruntime" and "onnxruntime" in result["protocol"]
    assert result["protocol"]["clock"] == "cpu"
    rows = result["backends"]["tiny"]
    assert set(rows) == {"torch", "onnxruntime", "onnxruntime-int8"}
    assert rows["torch"]["latency_ms"] == result["models"]["tiny"]["latency_ms"]
    for row in rows.values():
        assert row["steps_per_s"] == pytest.approx(1000 / row["latency_ms"])
        assert row["speedup"] == pytest.approx(rows["torch"]["latency_ms"] / row["latency_ms"])
    assert rows["torch"]["speedup"] == pytest.approx(1.0)
    assert "| tiny | onnxruntime-int8 |" in capsys.readouterr().out


def test_bench_cpu_clock_needs_one_thread(capsys):
    assert cli.main(["bench", "efficiency", "--presets", "student-small", "--clock", "cpu", "--threads", "2"]) == 2
    assert "cpu with 1 thread" in capsys.readouterr().err


def test_predict_with_an_onnx_export_writes_the_pytorch_agents_predictions(tiny_root, tmp_path, capsys):
    from qad.train.data import load_data

    val = load_data(tiny_root, "r2r", ["val_unseen"])
    env = NavEnv(val.graphs, val.features, max_steps=15)
    for seed in range(50):          # an untrained agent that walks (most random ones stop at once)
        torch.manual_seed(seed)
        model = Navigator(get_config("student", **TINY_MODEL)).eval()
        with torch.no_grad():
            walks = rollout(model, env, val.splits["val_unseen"], val.tokenizer, mode="argmax").trajectories
        if max(len(t["trajectory"]) for t in walks) >= 3:
            break
    run = tmp_path / "run"
    model.save_pretrained(run / "best")
    assert cli.main(["export", "onnx", "--run", str(run), "--out", str(tmp_path / "deploy")]) == 0
    common = ["predict", "--run", str(run), "--data-root", str(tiny_root), "--split", "val_unseen"]
    assert cli.main([*common, "--out", str(tmp_path / "torch.json")]) == 0
    assert cli.main([*common, "--onnx", str(tmp_path / "deploy"), "--out", str(tmp_path / "onnx.json")]) == 0
    torch_preds = json.loads((tmp_path / "torch.json").read_text())
    onnx_preds = json.loads((tmp_path / "onnx.json").read_text())
    assert len(torch_preds) == 9                      # 3 val_unseen paths x 3 instructions
    assert [p["trajectory"] for p in onnx_preds] == [p["trajectory"] for p in torch_preds]
    assert max(len(p["trajectory"]) for p in torch_preds) >= 3          # the compared agents moved
