"""The heading rule a model learnt under travels with it: its config names it (the paper's presets the simulator's,
the demo's pair and configs saved before the field the exact one), run.json records it, every rollout of the model
runs under it, and a distillation between models of different rules is refused."""

from __future__ import annotations

import json
import math

import pytest

from qad.errors import ConfigError
from qad.models import NavigatorConfig, get_config
from qad.train.config import TrainConfig
from qad.train.runs import distill_student, predict, train

TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=4, text_init=False)
RECIPE = TrainConfig(iters=2, batch_size=3, lr=1e-3, warmup_iters=1, val_every=0, log_every=1,
                     train_alg="imitation", max_steps=6)


def _spec(tmp_path, rule: str) -> str:
    path = tmp_path / f"tiny-{rule}.json"
    path.write_text(get_config("student", **TINY, heading_rule=rule).to_json())
    return str(path)


def test_presets_name_their_rule_and_an_old_config_reads_as_exact():
    assert get_config("teacher-small").heading_rule == get_config("student").heading_rule == "simulator"
    assert get_config("demo-teacher").heading_rule == get_config("demo-student").heading_rule == "exact"
    old = json.loads(get_config("student-small").to_json())
    del old["heading_rule"]
    assert NavigatorConfig.from_dict(old).heading_rule == "exact"
    with pytest.raises(ConfigError, match="heading_rule"):
        get_config("student", heading_rule="duet")


def test_a_run_records_its_rule_and_its_rollouts_run_under_it(tiny_root, tmp_path):
    on_grid = {}
    for rule in ("simulator", "exact"):
        out = tmp_path / rule
        train(out, RECIPE, _spec(tmp_path, rule), tiny_root, progress=False)
        assert json.loads((out / "run.json").read_text())["heading_rule"] == rule
        _, preds = predict(out, "val_unseen", tmp_path / f"{rule}.json", data_root=tiny_root)
        headings = [h for p in preds for _, h, _ in p["trajectory"]]
        on_grid[rule] = all(abs(h / math.radians(30) - round(h / math.radians(30))) < 1e-9 for h in headings)
    assert on_grid == {"simulator": True, "exact": False}    # the tiny root's starts and moves are off the grid


def test_a_distillation_between_rules_is_refused_before_it_writes(tiny_root, tmp_path):
    teacher = tmp_path / "teacher"
    validated = TrainConfig(**{**RECIPE.to_dict(), "val_every": 2, "val_max_episodes": 2, "val_splits": ["val_unseen"]})
    train(teacher, validated, _spec(tmp_path, "exact"), tiny_root, progress=False)   # its best/ teaches
    out = tmp_path / "student"
    with pytest.raises(ConfigError, match="teacher learnt under the 'exact' heading rule.*'simulator'"):
        distill_student(out, teacher, _spec(tmp_path, "simulator"), RECIPE, data_root=tiny_root, progress=False)
    assert not out.exists()
