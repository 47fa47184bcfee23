"""Reliability, seventh pass: the leftovers of the sixth (a diverged loss drawn with its count, a viewer comparing a
run with itself, a user's folder that merely holds an entry named ``best``). A resume's feature bytes are checked in
tests/test_runplan.py."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from qad.cli import main
from qad.models import get_config
from qad.train.rundir import check_not_a_record, output_kind
from test_reliability3 import TINY, _one_line, _snapshot, _train_args, trained  # noqa: F401  (a fixture)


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


# ------------------------------------------------------------------ the seventh pass's hostile round
def test_a_name_with_a_newline_is_named_in_one_line(tiny_root, tmp_path, capsys):
    """Before, `--out 'afile/x<newline>y.json'` (or such a --data-root) printed its error on two lines."""
    afile = tmp_path / "afile"
    afile.write_text("keep")
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", f"{afile}/x\ny.json"]) == 2
    assert "x\\ny.json" in _one_line(capsys, "is a file, not a directory")
    assert main(["baseline", "--agent", "stop", "--data-root", str(tmp_path / "no\rroot"), "--out",
                 str(tmp_path / "b.json")]) == 2
    assert "no\\rroot" in _one_line(capsys, "--data-root", "not a directory")
    assert afile.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["afile", "tiny_root"]


def _a_run_with_links(tmp_path: Path) -> Path:
    """A train run as qad lays it out: its records, ``best`` a link into ``.ckpt/``."""
    run = tmp_path / "run"
    (run / ".ckpt" / "best.1").mkdir(parents=True)
    (run / "preds").mkdir()
    (run / "train_config.json").write_text("{}")
    (run / ".ckpt" / "best.1" / "model.safetensors").write_bytes(b"weights")
    (run / ".ckpt" / "best.1" / "trainer_state.json").write_text("{}")
    os.symlink(".ckpt/best.1", run / "best")
    return run


@pytest.mark.parametrize("where", ["best/mine.json", "best/../preds/mine.json", "best/features"])
def test_an_output_inside_a_runs_checkpoints_is_refused(tiny_root, tmp_path, capsys, where):
    """Before, `--out RUN/best/mine.json` was written into .ckpt/best.1/, deleted with that folder at best's next
    save; `RUN/best/../preds/x` (through the link) made .ckpt/preds/."""
    run = _a_run_with_links(tmp_path)
    before = _snapshot(run)
    out = run / where
    argv = (["features", "build", "--data-root", str(tiny_root), "--out", str(out)] if where.endswith("features")
            else ["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(out)])
    assert main(argv) == 2
    _one_line(capsys, f"--out {out}: lies in {run / '.ckpt'}", "replaced whole at its next save")
    assert _snapshot(run) == before and sorted(os.listdir(run / ".ckpt")) == ["best.1"]


def test_features_build_into_a_run_is_refused(tiny_root, tmp_path, capsys):
    """Before, `qad features build --out RUN` wrote views.h5 and objects.h5 among a train run's records."""
    run = _a_run_with_links(tmp_path)
    before = _snapshot(run)
    assert main(["features", "build", "--data-root", str(tiny_root), "--out", str(run)]) == 2
    _one_line(capsys, f"--out {run}: holds a qad train output, not a features one")
    assert _snapshot(run) == before


def test_what_does_not_fit_in_memory_is_one_line(tiny_root, tmp_path, capsys):
    """Before, `features build --dim 1000000000` and a model config of hidden_size 2**40 were a MemoryError and a
    RuntimeError traceback."""
    out = tmp_path / "f"
    with pytest.raises(SystemExit) as stop:
        main(["features", "build", "--data-root", str(tiny_root), "--out", str(out), "--dim", "1000000000"])
    assert stop.value.code == 2 and not out.exists()
    _one_line(capsys, "--dim", "expected an integer in [1, 16384]")
    cfg = tmp_path / "huge.json"
    cfg.write_text(get_config("student", **{**TINY, "hidden_size": 2**40, "num_heads": 1}).to_json())
    run = tmp_path / "run"
    assert main([*_train_args(tiny_root, tmp_path, run), "--config", str(cfg)]) == 1
    _one_line(capsys, "not enough memory", "can't allocate memory")
    assert not run.exists()


def test_a_link_loop_is_one_line(tiny_root, tmp_path, capsys):
    """Before, a `--out` (or a run's `best`) that links to itself was a RuntimeError traceback."""
    os.symlink("loop.json", tmp_path / "loop.json")
    loop = tmp_path / "loop.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(loop)]) == 2
    _one_line(capsys, "Symlink loop", "loop.json", "a link that leads back to itself")
    assert os.readlink(tmp_path / "loop.json") == "loop.json"


def _a_resumable_run(tmp_path: Path, root: Path, **record) -> Path:
    from qad.train.config import TrainConfig

    run = tmp_path / "run"
    run.mkdir()
    TrainConfig(iters=2).save(run / "train_config.json")
    (run / "run.json").write_text(json.dumps({"stage": "train", "data_root": str(root), **record}))
    return run


@pytest.mark.parametrize("record, needle", [
    ({"data_root": 5}, "data_root 5: expected null or a string"),
    ({"view_features": 7}, "view_features 7: expected null or a string"),
    ({"data_root": "/data\u0000root"}, "(an absolute path without control characters)"),
    ({"feature_digests": "x"}, 'feature_digests "x": expected null or dict'),
    ({"view_feature_mix": ["a.h5", 3]}, "view_feature_mix"),
])
def test_a_damaged_run_record_is_refused_on_resume(tiny_root, tmp_path, capsys, record, needle):
    """Before, a data_root or view_features of a number was a TypeError traceback, a data_root with a NUL blamed the
    root's features, a feature_digests of a string turned the resume's feature check off without a word."""
    run = _a_resumable_run(tmp_path, tiny_root, **record)
    before = _snapshot(run)
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    _one_line(capsys, str(run / "run.json"), needle)
    assert _snapshot(run) == before


def test_a_run_record_that_is_no_object_is_refused_and_a_moved_root_named(tiny_root, tmp_path, capsys):
    """Before, `qad predict` read a run.json of [] as a run that recorded nothing (the root's features instead of
    the run's); a resume whose data root was moved said "no view features and no object boxes"."""
    run = _a_resumable_run(tmp_path, tiny_root)
    (run / "run.json").write_text("[]")
    out = tmp_path / "p.json"
    assert main(["predict", "--run", str(run), "--data-root", str(tiny_root), "--out", str(out)]) == 2
    _one_line(capsys, str(run / "run.json"), "not a run record (a JSON object), got list")
    (run / "run.json").write_text(json.dumps({"stage": "train", "data_root": str(tmp_path / "moved")}))
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    _one_line(capsys, f"the data root it trained on, {tmp_path / 'moved'}, is not a folder")
    assert not out.exists()


@pytest.mark.parametrize("damage", ["iter -1", "iter '2'", "digest of a string"])
def test_a_damaged_trainer_state_or_feature_digest_is_refused_on_resume(trained, tmp_path, capsys,  # noqa: F811
                                                                         damage):
    """Before, a last/trainer_state.json of iter -1 trained 3 iterations of a run of 2 without a word; a
    feature_digests entry of a string was an AttributeError traceback."""
    _, finished = trained
    run = tmp_path / "run"
    shutil.copytree(finished, run, symlinks=True)
    state_file = run / "last" / "trainer_state.json"
    state = json.loads(state_file.read_text())
    state["finished"] = False
    if damage.startswith("iter"):
        state["iter"] = -1 if damage == "iter -1" else "2"
    else:
        info = json.loads((run / "run.json").read_text())
        info["feature_digests"]["views"] = "x"
        (run / "run.json").write_text(json.dumps(info))
    state_file.write_text(json.dumps(state))
    before = _snapshot(run)
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    if damage.startswith("iter"):
        _one_line(capsys, str(state_file), "expected the count of iterations done, an integer >= 0")
    else:
        _one_line(capsys, str(run / "run.json"), "feature_digests views: not a digest record")
    assert _snapshot(run) == before


def test_reproduce_refuses_a_seed_given_twice(tiny_root, tmp_path, capsys, monkeypatch):
    """Before, `--seeds 1 1` reused seed 1's runs for the second and reported a mean and std over 2 seeds, std 0."""
    import qad.pipeline

    def must_not_run(*args, **kwargs):
        raise AssertionError("the reproduction started")

    monkeypatch.setattr(qad.pipeline, "run_reproduce", must_not_run)
    out = tmp_path / "rep"
    assert main(["reproduce", "--budget", "tiny", "--data-root", str(tiny_root), "--seeds", "1", "1", "--out",
                 str(out)]) == 2
    _one_line(capsys, "--seeds: 1 given twice")
    assert not out.exists()


def test_a_file_output_that_ends_with_a_slash_is_refused(tmp_path, capsys):
    from qad.errors import ConfigError
    from qad.train.rundir import check_out_file

    with pytest.raises(ConfigError, match="names a folder"):
        check_out_file(f"{tmp_path}/figures/")
    assert not (tmp_path / "figures").exists()
    (tmp_path / "log.jsonl").write_text('{"iter": 1, "loss": 2.0}\n')
    code = main(["viz", "curves", "--log", str(tmp_path / "log.jsonl"), "--out", f"{tmp_path}/c.png/"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "names a folder" in err and not (tmp_path / "c.png").exists()
