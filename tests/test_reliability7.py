"""Reliability, seventh pass: the leftovers of the sixth (a diverged loss drawn with its count, a viewer comparing a
run with itself, a user's folder that merely holds an entry named ``best``). A resume's feature bytes are checked in
tests/test_runplan.py."""

from __future__ import annotations

import json
import os

import pytest

from qad.cli import main
from qad.train.rundir import check_not_a_record, output_kind


def test_a_diverged_loss_is_drawn_with_the_count_of_values_left_out(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg", force=True)
    from qad.viz import charts

    figures = []
    monkeypatch.setattr(charts, "save_figure", lambda fig, out: figures.append(fig) or out)
    log = tmp_path / "log.jsonl"
    rows = [{"iter": i, "loss": 1.0 / (i + 1), "sr": 10.0 * i} for i in range(6)]
    rows[3]["loss"], rows[4]["loss"] = float("inf"), float("nan")
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))      # json writes Infinity and NaN
    charts.plot_curves(log, tmp_path / "c.png")
    labels = [t.get_text() for ax in figures[0].axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert "loss (2 non-finite left out)" in labels and "sr" in labels
    lines = {line.get_label(): line for ax in figures[0].axes for line in ax.get_lines()}
    assert list(lines["loss (2 non-finite left out)"].get_xdata()) == [0.0, 1.0, 2.0, 5.0]


def test_the_viewer_refuses_a_student_that_is_the_run_itself(tiny_root, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    out = tmp_path / "e.html"
    code = main(["viz", "episode", "--run", str(run), "--student", str(tmp_path / "." / "run"), "--instr-id", "5_0",
                 "--data-root", str(tiny_root), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "is the --run itself" in err and not out.exists()


def test_a_users_folder_holding_an_entry_named_best_is_not_a_run(tmp_path):
    folder = tmp_path / "pictures"
    (folder / "best").mkdir(parents=True)                              # the user's best pictures
    (folder / "best" / "a.png").write_bytes(b"png")
    (folder / "last").write_text("a note")
    (folder / "results.json").write_text("{}")
    assert output_kind(folder) is None
    check_not_a_record(folder / "results.json")                        # the user's own file: theirs to replace
    check_not_a_record(folder / "best" / "a.png")
    run = tmp_path / "run"                                             # qad's layout: a link into .ckpt/
    (run / ".ckpt" / "best.1").mkdir(parents=True)
    (run / ".ckpt" / "best.1" / "model.safetensors").write_bytes(b"w")
    os.symlink(".ckpt/best.1", run / "best")
    assert output_kind(run) == "train"
    os.symlink(".ckpt/last.9", run / "last")                           # dangling: a damaged run is still a run
    (run / ".ckpt" / "best.1" / "model.safetensors").unlink()
    (run / ".ckpt" / "best.1").rmdir()
    assert output_kind(run) == "train"
    plain = tmp_path / "copied"                                        # a checkpoint copied without links
    (plain / "last").mkdir(parents=True)
    (plain / "last" / "trainer_state.json").write_text("{}")
    assert output_kind(plain) == "train"
    (plain / "log.jsonl").write_text("")
    with pytest.raises(Exception, match="is a record of the qad train output"):
        check_not_a_record(plain / "log.jsonl")
