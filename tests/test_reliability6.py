"""Issue 34, sixth pass: what the sixth hostile round found. Each test asserts what survives on disk and the one line
printed (docs/reliability.md lists each promise with its test)."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from qad.cli import main
from test_reliability3 import _one_line, _snapshot
from test_reliability5 import _preds


def _a_run(tmp_path: Path) -> Path:
    """A train run folder as far as the output rule reads it: its records and its validation predictions."""
    run = tmp_path / "run"
    (run / "preds").mkdir(parents=True)
    (run / "train_config.json").write_text("{}")
    (run / "run.json").write_text(json.dumps({"stage": "train"}))
    (run / "preds" / "val_unseen.json").write_text('[{"instr_id": "5_0", "trajectory": [["b0", 0, 0]]}]')
    return run


# ------------------------------------------------------------------ outputs
@pytest.mark.parametrize("command", ["baseline", "evaluate"])
def test_a_file_output_never_replaces_a_runs_validation_predictions(tiny_root, tmp_path, capsys, command):
    """Before, `qad baseline --agent stop --out RUN/preds/val_unseen.json` replaced the run's own predictions."""
    run = _a_run(tmp_path)
    before = _snapshot(run)
    target = run / "preds" / "val_unseen.json"
    argv = {"baseline": ["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(target)],
            "evaluate": ["evaluate", "--data-root", str(tiny_root), "--preds", str(_preds(tmp_path)),
                         "--out", str(target)]}[command]
    assert main(argv) == 2
    _one_line(capsys, str(target), f"is a file of the qad train output {run}")
    assert _snapshot(run) == before
    new = run / "preds" / "mine.json"  # a new file beside them is written
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(new)]) == 0
    assert new.is_file() and (run / "preds" / "val_unseen.json").read_bytes() == before["preds/val_unseen.json"]


@pytest.mark.parametrize("under", [False, True])
def test_device_check_out_a_file_is_one_line(tmp_path, under):
    """Before, `python -m qad.commands.device_check --out FILE` was a FileExistsError traceback."""
    afile = tmp_path / "afile"
    afile.write_text("keep")
    out = afile / "x" if under else afile
    done = subprocess.run([sys.executable, "-m", "qad.commands.device_check", "--out", str(out), "--device", "cpu"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("device-check: error: --out") and str(out) in lines[0], lines
    assert "Traceback" not in done.stderr and afile.read_text() == "keep"


# ------------------------------------------------------------------ records
CORNERS = {c: {"heading": h, "elevation": e} for c, (h, e) in
           zip(("left_top", "right_top", "right_bottom", "left_bottom"),
               ((0.2, 0.6), (0.3, 0.6), (0.3, 0.4), (0.2, 0.4)))}
SOON = {"path_id": 3, "scan": "scanB", "path": ["b0", "b1"], "heading": 1.0,
        "instructions": [{"full": "find the kitchen cabinet in the kitchen next to the fridge", "short": "cabinet"}],
        "bboxes": [{"image_id": "b1", "pseudo_label": {"obj_id": "3"}, "target": CORNERS}]}


@pytest.mark.parametrize("field, value", [("heading", "0.2"), ("elevation", True), ("heading", None)])
def test_soon_corner_angles_of_the_wrong_type_are_refused(tiny_root, tmp_path, capsys, field, value):
    """Before, a corner heading "0.2" read as 0.2 rad and an elevation `true` as 1.0 rad, exit 0."""
    record = copy.deepcopy(SOON)
    record["bboxes"][0]["target"]["left_top"][field] = value
    path = tiny_root / "SOON" / "val_unseen.jsonl"
    path.parent.mkdir()
    path.write_text(json.dumps(record) + "\n")
    out = tmp_path / "o.json"
    assert main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--dataset", "soon",
                 "--split", "val_unseen", "--out", str(out)]) == 2
    _one_line(capsys, str(path), "[path_id 3, bboxes[0]]", "left_top")
    assert not out.exists()


def _edit_connectivity(root: Path, edit) -> Path:
    path = root / "connectivity" / "scanB_connectivity.json"
    records = json.loads(path.read_text())
    edit(records)
    path.write_text(json.dumps(records))
    return path


def test_a_viewpoint_id_with_a_control_character_is_named_in_the_graph(tiny_root, tmp_path, capsys):
    """Before, an image_id "b0\\x00" was "viewpoint b0 is not in scan scanB", blaming the annotation file."""
    path = _edit_connectivity(tiny_root, lambda recs: recs[0].update(image_id="b0\x00"))
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(_preds(tmp_path))]) == 2
    line = _one_line(capsys, str(path), "[#0]", "image_id holds a control character")
    assert "\x00" not in line


def test_poses_too_far_apart_for_a_finite_distance_are_named(tiny_root, tmp_path, capsys):
    """Before, poses of 1e300 (each finite, their distance not) were "goal is unreachable from the start"."""

    def far(recs):
        for i, rec in enumerate(recs):
            rec["pose"][3] = 1e300 * i

    path = _edit_connectivity(tiny_root, far)
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(_preds(tmp_path))]) == 2
    _one_line(capsys, str(path), "has no finite length")


# ------------------------------------------------------------------ pictures
@pytest.mark.parametrize("params", [-2, "7M", 0])
def test_a_tradeoff_with_params_that_are_no_count_is_refused(tmp_path, capsys, params):
    """Before, params -2 was drawn as "-2M" and "7M" left out of the label, exit 0."""
    results = tmp_path / "r.json"
    results.write_text(json.dumps({"models": {"a": {"gflops": 1, "params": params}}, "results": {"a": {"sr": 30}}}))
    out = tmp_path / "t.png"
    assert main(["viz", "tradeoff", "--results", str(results), "--out", str(out)]) == 2
    _one_line(capsys, str(results), "[a]", "params must be a positive count")
    assert not out.exists()


def _run_with_log(tmp_path: Path, name: str) -> Path:
    run = tmp_path / name
    run.mkdir()
    run.joinpath("log.jsonl").write_text("".join(
        json.dumps({"iter": i, "seconds": 10.0 * i, "val_unseen/sr": 10.0 * i, "val_unseen/spl": 5.0 * i}) + "\n"
        for i in (1, 2, 3)))
    return run


def test_viz_learning_refuses_a_label_given_twice(tmp_path, capsys):
    """Before, `--run a=RUN1 --run a=RUN2` drew RUN2 alone: RUN1 was dropped without a word."""
    one, two = _run_with_log(tmp_path, "one"), _run_with_log(tmp_path, "two")
    out = tmp_path / "l.png"
    assert main(["viz", "learning", "--run", f"a={one}", "--run", f"a={two}", "--out", str(out)]) == 2
    _one_line(capsys, "the label 'a' is given twice", str(one))
    assert not out.exists()


@pytest.mark.parametrize("patience", ["0", "-3"])
def test_viz_learning_refuses_a_patience_below_one(tmp_path, capsys, patience):
    """Before, `--patience -3` called every best a plateau, exit 0."""
    out = tmp_path / "l.png"
    with pytest.raises(SystemExit) as stop:
        main(["viz", "learning", "--run", f"a={_run_with_log(tmp_path, 'one')}", "--patience", patience,
              "--out", str(out)])
    assert stop.value.code == 2
    _one_line(capsys, "--patience", "expected an integer >= 1")
    assert not out.exists()
