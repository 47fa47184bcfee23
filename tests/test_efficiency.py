"""The efficiency benchmark: protocol inputs, counts, and `qad bench efficiency` on a tiny preset."""

from __future__ import annotations

import json

import pytest
import torch

from qad import cli
from qad.eval.efficiency import benchmark, flopcounter_gflops, parameter_counts, thop_gflops
from qad.models import Navigator, NavigatorConfig
from qad.models import config as config_module
from qad.models.protocol import make_protocol_inputs

TINY = dict(hidden_size=32, num_heads=4, text_init=False, text_layers=1, pano_layers=1, nqg_layers=1,
            iqa_layers=1, num_local_queries=4, num_global_queries=4, img_feat_dim=16)


@pytest.fixture
def tiny_bert(tmp_path):
    folder = tmp_path / "tiny-bert"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({
        "model_type": "bert", "vocab_size": 30522, "hidden_size": 16, "num_hidden_layers": 1,
        "num_attention_heads": 2, "intermediate_size": 32, "max_position_embeddings": 64}))
    return str(folder)


def test_protocol_inputs_follow_the_paper(tiny_bert):
    cfg = NavigatorConfig(**TINY, text_encoder=tiny_bert)
    x = make_protocol_inputs(cfg, batch=8)
    assert x.txt_ids.shape == (8, 44) and x.view_feats.shape == (8, 36, 16)
    assert (x.nav_types == 1).sum(1).tolist() == [3] * 8
    assert x.gmap_embeds.shape == (8, 10, 32) and x.gmap_visited.sum(1).tolist() == [6] * 8
    model = Navigator(cfg).eval()
    with torch.no_grad():
        views = model.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask)
        out = model.navigate(x.nav_inputs(model.encode_text(x.txt_ids, x.txt_mask), views))
    # the actions are [STOP] and the three frontier nodes, which are the three candidates
    assert out.fused_mask.sum(1).tolist() == [4] * 8
    assert out.fused_mask[:, [0, 7, 8, 9]].all()


def test_counts(tiny_bert):
    cfg = NavigatorConfig(**TINY, text_encoder=tiny_bert)
    model = Navigator(cfg).eval()
    counts = parameter_counts(model)
    assert counts["params"] - counts["params_no_embed"] == 30522 * 16
    assert counts["params_text"] + counts["params_pano"] + counts["params_nav"] == counts["params"]
    thop_g, counter_g = thop_gflops(model), flopcounter_gflops(model)
    assert 0 < thop_g and 0 < counter_g
    # thop is blind to the attention products; FlopCounterMode sees them, so it counts at least as much
    # of the linear layers, but not several times more
    assert 0.3 * counter_g < thop_g < 2 * counter_g
    assert not any("total_ops" in k for k in model.state_dict())   # thop worked on a copy
    deeper = Navigator(NavigatorConfig(**{**TINY, "iqa_layers": 3}, text_encoder=tiny_bert)).eval()
    assert flopcounter_gflops(deeper) > counter_g


def test_bench_command_writes_the_json_schema(tiny_bert, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(config_module.PRESETS, "tiny", dict(TINY, text_encoder=tiny_bert))
    monkeypatch.setitem(config_module.PRESETS, "tiny-dense", dict(TINY, text_encoder=tiny_bert,
                                                                  interaction="dense", cross_layers=1))
    out = tmp_path / "eff.json"
    code = cli.main(["bench", "efficiency", "--presets", "tiny", "tiny-dense", "--repeats", "3", "--warmup", "1",
                     "--threads", "1", "--out", str(out)])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["protocol"]["threads"] == 1 and result["protocol"]["txt_len"] == 44
    assert set(result["models"]) == {"tiny", "tiny-dense"}
    for row in result["models"].values():
        assert {"params", "params_no_embed", "gflops", "gflops_flopcounter", "latency_ms", "steps_per_s"} <= set(row)
        assert row["latency_ms"] > 0
        assert row["steps_per_s"] == pytest.approx(1000 / row["latency_ms"])
    assert "| tiny |" in capsys.readouterr().out


def test_bench_rejects_unknown_presets(capsys):
    assert cli.main(["bench", "efficiency", "--presets", "gigantic"]) == 2
    assert "gigantic" in capsys.readouterr().err


def test_benchmark_accepts_configs(tiny_bert):
    result = benchmark(["mine"], threads=1, repeats=2, warmup=0,
                       configs={"mine": NavigatorConfig(**TINY, text_encoder=tiny_bert, interaction="shared")})
    assert result["models"]["mine"]["interaction"] == "shared"


def test_bench_picks_up_bench_modules(tmp_path, monkeypatch, capsys):
    """A ``qad.commands.bench_<name>`` module with ``register_bench`` becomes ``qad bench <name>``."""
    from qad import commands

    plugin = tmp_path / "plugins"
    plugin.mkdir()
    (plugin / "bench_hello.py").write_text(
        "def register_bench(sub):\n"
        "    p = sub.add_parser('hello')\n"
        "    p.set_defaults(func=lambda args: print('hello bench') or 0)\n")
    monkeypatch.setattr(commands, "__path__", [*commands.__path__, str(plugin)])
    assert cli.main(["bench", "hello"]) == 0
    assert "hello bench" in capsys.readouterr().out
