"""The end-to-end pipelines at a smoke-test budget."""

import json

import pytest

from qad.pipeline import TABLES, run_reproduce


@pytest.mark.slow
def test_reproduce_writes_every_table_row(tiny_root, tmp_path):
    tables = run_reproduce(tiny_root, tmp_path / "repro", budget="tiny", seeds=(0,), log=lambda msg: None)
    assert set(tables) == set(TABLES)
    for title, rows in tables.items():
        assert [r["model"] for r in rows] == TABLES[title]
        for row in rows:
            assert 0 <= row["sr"] <= 100 and row["gflops"] > 0 and row["steps_per_s"] > 0
    saved = json.loads((tmp_path / "repro" / "tables.json").read_text())
    assert saved["tables"]["core ablations"][0]["model"] == "teacher (QAD)"
    assert "## distillation targets" in (tmp_path / "repro" / "tables.md").read_text()
    # a second run reuses every finished run (no training): it must not change the numbers
    again = run_reproduce(tiny_root, tmp_path / "repro", budget="tiny", seeds=(0,), log=lambda msg: None)
    assert [r["sr"] for r in again["core ablations"]] == [r["sr"] for r in tables["core ablations"]]
