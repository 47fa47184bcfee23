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


@pytest.mark.slow
def test_demo_runs_end_to_end_and_reuses_its_steps(tiny_root, tmp_path, capsys):
    from PIL import Image

    from qad.cli import main

    out = tmp_path / "demo"
    argv = ["demo", "--data-root", str(tiny_root), "--iters", "2", "--distill-iters", "2", "--out", str(out)]
    assert main(argv) == 0
    md = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    for section in ("Results (val_unseen)", "A trajectory", "Accuracy vs cost", "Training curves"):
        assert section in md and section in html
    pictures = sorted((out / "figures").glob("*.png"))
    assert {p.stem for p in pictures} >= {"trajectory", "tradeoff", "curves_teacher", "curves_student"}
    for picture in pictures:
        assert picture.name in md
        pixels = Image.open(picture).convert("L")
        assert pixels.size[0] > 200 and pixels.getextrema()[0] < pixels.getextrema()[1]   # not blank
    results = json.loads((out / "results.json").read_text())["results"]
    assert set(results) == {"teacher", "student", "random"}
    assert all(0 <= r["sr"] <= 100 for r in results.values())
    capsys.readouterr()
    assert main(argv) == 0                              # the second run trains nothing again
    log = capsys.readouterr()
    assert "reusing" in log.out + log.err and "training teacher" not in log.out + log.err
