"""Query-slot diversity (qad.eval.slots) and the slots' init scale (``slot_init_std``)."""

from __future__ import annotations

import math

import pytest
import torch

from qad.env import NavEnv
from qad.errors import ConfigError
from qad.eval.slots import measure_slots, slot_diversity, slot_lines
from qad.models import Navigator, get_config
from qad.train.data import load_data

TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=3, text_init=False)


def test_slot_diversity_of_orthogonal_identical_and_two_direction_slots():
    eye = torch.eye(4, 6)[None] * 3.0                     # 4 orthogonal slots of equal norm
    same = torch.ones(1, 4, 6)                            # 4 copies of one direction
    two = torch.tensor([[[1.0, 0], [1, 0], [0, 1], [0, 1]]])  # two directions, two slots each
    cos, rank = slot_diversity(torch.cat([eye, same]))
    assert cos.tolist() == pytest.approx([0.0, 1.0], abs=1e-9)
    assert rank.tolist() == pytest.approx([4.0, 1.0], abs=1e-9)
    cos, rank = slot_diversity(two)
    assert float(cos) == pytest.approx(4 / 12)            # 4 of the 12 ordered pairs of different slots agree
    assert float(rank) == pytest.approx(2.0)


def test_slot_init_std_sets_the_slots_scale_and_nothing_else():
    torch.manual_seed(0)
    small = Navigator(get_config("student", **{**TINY, "num_local_queries": 64}))
    torch.manual_seed(0)
    large = Navigator(get_config("student", **{**TINY, "num_local_queries": 64}, slot_init_std=1.0))
    gen_s, gen_l = small.interaction.generator, large.interaction.generator
    assert float(gen_s.local_queries.detach().std()) == pytest.approx(0.02, rel=0.1)
    assert float(gen_l.local_queries.detach().std()) == pytest.approx(1.0, rel=0.1)
    assert torch.allclose(gen_l.local_queries, gen_s.local_queries * 50)  # the same draw, scaled
    rest = {k: v for k, v in small.state_dict().items() if "queries" not in k}
    assert all(torch.equal(v, large.state_dict()[k]) for k, v in rest.items())
    with pytest.raises(ConfigError, match="slot_init_std"):
        get_config("student", slot_init_std=0.0)


def test_measure_slots_reports_each_branch_per_step(tiny_root):
    data = load_data(tiny_root, "r2r", ["val_unseen"], progress=False)
    env = NavEnv(data.graphs, data.features, max_steps=4)
    torch.manual_seed(0)
    model = Navigator(get_config("student", **TINY, img_feat_dim=data.features.dim))
    report = measure_slots(model, env, data.splits["val_unseen"], data.tokenizer, batch_size=4)
    assert set(report.overall) == {"local", "global"} and report.episodes == len(data.splits["val_unseen"])
    assert report.overall["local"]["k"] == 4 and report.overall["global"]["k"] == 3
    first = report.steps["local"][0]
    assert first["step"] == 0 and first["agents"] == len(data.splits["val_unseen"])
    for branch in ("local", "global"):
        o = report.overall[branch]
        assert -1 <= o["mean_cos"] <= 1 and 1 <= o["eff_rank"] <= report.overall[branch]["k"] + 1e-9
    assert any("effective rank" in line for line in slot_lines("m", report))
    dense = Navigator(get_config("dense", hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, cross_layers=1,
                                 text_init=False, img_feat_dim=data.features.dim))
    assert slot_lines("d", measure_slots(dense, env, data.splits["val_unseen"][:1], data.tokenizer)) == \
        ["d: no query slots"]
    assert not math.isnan(first["mean_cos"])
