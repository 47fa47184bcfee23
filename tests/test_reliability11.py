"""Reliability, eleventh pass: the eleventh hostile round's failures, one test per class (what survives on disk and
the one line printed)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import test_reliability3
from qad.cli import main
from test_reliability3 import TINY, _one_line, _snapshot
from test_reliability9 import _checkpoint, distilling  # noqa: F401  (a fixture)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """``test_reliability3``'s tiny finished train run (its folder)."""
    return test_reliability3.trained.__wrapped__(tmp_path_factory)[1]


def _pretrained(root: Path, tmp: Path) -> Path:
    """A tiny finished pretraining run: ``last/`` and no ``best/`` (a pretraining run validates nothing)."""
    from qad.models import get_config

    cfg = tmp / "tiny.json"
    cfg.write_text(get_config("student", **TINY).to_json())
    run = tmp / "pre"
    argv = ["pretrain", "--data-root", str(root), "--config", str(cfg), "--iters", "2", "--batch-size", "3",
            "--val-every", "0", "--no-progress", "--out", str(run)]
    assert main(argv) == 0
    assert (run / "last").is_symlink() and not (run / "best").exists()
    return run


def test_an_output_in_a_checkpoint_a_run_has_not_made_yet_is_refused(tiny_root, tmp_path, capsys):
    """Before, ``qad baseline --out PRE/best/mine.json`` of a pretraining run (no best/ there) wrote a real best/
    folder with exit 0, and the run's next start (``qad pretrain --resume``) adopted it into .ckpt/ as an
    interrupted save and removed it, the user's predictions with it ("removed .ckpt/best.2 (an interrupted save)")."""
    run = _pretrained(tiny_root, tmp_path)
    before = _snapshot(run)
    for argv, out in (
        (["baseline", "--agent", "stop", "--data-root", str(tiny_root)], run / "best" / "mine.json"),
        (["viz", "curves", "--log", str(run / "log.jsonl")], run / "best" / "curves.png"),
        (["features", "build", "--data-root", str(tiny_root)], run / "best"),
    ):
        assert main([*argv, "--out", str(out)]) == 2
        _one_line(capsys, f"--out {out}: lies in {run / 'best'}, a checkpoint of the qad train output {run}",
                  "replaced whole at its next save")
        assert _snapshot(run) == before and not (run / "best").exists()
    mine = tmp_path / "mine"                                            # a user's folder, not a run: written
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(mine / "best" / "p.json")
                 ]) == 0
    assert (mine / "best" / "p.json").is_file()


def test_a_resume_by_the_command_of_another_stage_is_refused(trained_run, distilling, tmp_path, capsys):  # noqa: F811
    """Before, ``qad train --resume --out DISTILL/finetune`` went on with a distillation's fine-tuning stage without
    its teacher (no NTD nor KL loss in its log, exit 0), and ``qad pretrain --resume`` of a train run trained it with
    the pretraining losses (refused only by luck, by the optimizer's parameter groups, in a line about them)."""
    run = tmp_path / "run"
    shutil.copytree(trained_run, run, symlinks=True)
    before = _snapshot(run)
    assert main(["pretrain", "--resume", "--out", str(run), "--no-progress"]) == 2
    _one_line(capsys, f"--resume {run}: a qad train run (run.json: stage 'train'), not a pretrain one",
              "continue it with qad train --resume")
    assert _snapshot(run) == before
    done = tmp_path / "done"
    assert main(distilling(done, _checkpoint(tmp_path / "teacher"))) == 0
    state = done / "finetune" / "last" / "trainer_state.json"        # as a kill leaves it: not finished
    state.write_text(json.dumps(dict(json.loads(state.read_text()), finished=False)))
    before = _snapshot(done)
    for command, stage in (("train", "finetune"), ("pretrain", "pretrain"), ("train", "pretrain")):
        assert main([command, "--resume", "--out", str(done / stage), "--no-progress"]) == 2
        _one_line(capsys, f"--resume {done / stage}: a stage of the distillation {done}",
                  f"not a {command} run", f"continue it with qad distill --resume --out {done}")
        assert _snapshot(done) == before
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 0  # its own command: as before


def test_demo_weights_that_are_a_file_are_named_so(tmp_path, capsys):
    """Before, ``qad demo --weights FILE`` said "FILE/MANIFEST.json: cannot read: [Errno 20] Not a directory" (the
    tenth round's ONNX-folder message, in the demo)."""
    weights = tmp_path / "weights.tar"
    weights.write_bytes(b"not a folder")
    out = tmp_path / "demo"
    assert main(["demo", "--weights", str(weights), "--out", str(out), "--no-progress"]) == 2
    line = _one_line(capsys, f"{weights}: a file, not a folder of shipped weights (one holding MANIFEST.json")
    assert "Not a directory" not in line and not out.exists() and weights.read_bytes() == b"not a folder"


def test_a_value_of_megabytes_quoted_in_an_error_is_shortened(tiny_root, tmp_path, capsys):
    """The tenth round shortened a long record id; a long value quoted in the message itself was still echoed
    whole: a 1-MB viewpoint id in a predictions step, a heading of a million numbers in an annotation record, a
    1-MB unknown key in a train config were each one "line" of megabytes."""
    preds = tmp_path / "preds.json"
    assert main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--out", str(preds)]) == 0
    entries = json.loads(preds.read_text())
    entries[0]["trajectory"].append(["v" * 1_000_000, 0.0, 0.0])
    preds.write_text(json.dumps(entries))
    out = tmp_path / "scores.json"
    capsys.readouterr()
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--out", str(out)]) == 2
    line = _one_line(capsys, f"{preds} [", "viewpoint vvv", "... (1000000 characters) is not in scan scanB")
    assert len(line) < 500 and not out.exists()
    split = tiny_root / "R2R" / "R2R_val_unseen.json"
    records = json.loads(split.read_text())
    records[0]["heading"] = [0.0] * 1_000_000
    split.write_text(json.dumps(records))
    entries[0]["trajectory"].pop()
    preds.write_text(json.dumps(entries))
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--out", str(out)]) == 2
    line = _one_line(capsys, f"{split} [", "field heading must be a finite number", "characters left out) ... ")
    assert len(line) < 10_100 and line.endswith(", 0.0]") and not out.exists()
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"z" * 1_000_000: 1}))
    run = tmp_path / "run"
    assert main(["train", "--data-root", str(tiny_root), "--train-config", str(recipe), "--out", str(run)]) == 2
    line = _one_line(capsys, f"{recipe}: unknown field(s) zzz", "... (1000000 characters)")
    assert len(line) < 1500 and not run.exists()


def test_a_graph_file_of_another_export_is_refused(tiny_root, tmp_path, capsys, monkeypatch):
    """Before, an export folder whose navigate.onnx was another graph (text.onnx copied over it) was loaded and
    failed inside the rollout (a KeyError traceback), and one whose navigate.onnx came from another run's export
    of the same architecture drove the run's predictions with another model's weights, exit 0: the sidecar's
    source_sha256 named the run, the graph files were not checked."""
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    one, other = _checkpoint(tmp_path / "one"), _checkpoint(tmp_path / "other")
    export, theirs = tmp_path / "onnx", tmp_path / "theirs"
    assert main(["export", "onnx", "--run", str(one), "--out", str(export)]) == 0
    assert main(["export", "onnx", "--run", str(other), "--out", str(theirs), "--int8"]) == 0
    meta = json.loads((export / "onnx_export.json").read_text())
    assert all(len(meta["graphs"][g]["sha256"]) == 64 for g in ("text", "panorama", "navigate"))
    preds = tmp_path / "p.json"

    def predict(folder: Path) -> int:
        capsys.readouterr()
        return main(["predict", "--run", str(one), "--onnx", str(folder), "--data-root", str(tiny_root), "--out",
                     str(preds)])

    navigate = (export / "navigate.onnx").read_bytes()
    for source in (theirs / "navigate.onnx", export / "text.onnx"):
        (export / "navigate.onnx").write_bytes(source.read_bytes())
        assert predict(export) == 2
        _one_line(capsys, f"{export / 'navigate.onnx'}: changed since it was exported", "onnx_export.json records")
        assert not preds.exists()
    (export / "navigate.onnx").write_bytes((export / "text.onnx").read_bytes())
    for graph in meta["graphs"].values():                               # an export made before the digests
        del graph["sha256"]
    (export / "onnx_export.json").write_text(json.dumps(meta))
    assert predict(export) == 2
    _one_line(capsys, f"{export / 'navigate.onnx'}: a graph of inputs txt_ids, txt_mask, not the navigate graph")
    (export / "navigate.onnx").write_bytes(navigate)
    assert predict(export) == 0 and preds.is_file()                    # read, with a note that it is unchecked
    assert "records no digest of its graph files (older qad): not checked" in capsys.readouterr().err
    preds.unlink()
    theirs_int8 = tmp_path / "theirs_int8"
    assert main(["predict", "--run", str(other), "--onnx", str(theirs_int8), "--data-root", str(tiny_root), "--out",
                 str(preds)]) == 0                                      # an int8 export's digests are its own


def test_predict_refuses_a_backend_typed_beside_onnx(trained_run, tiny_root, tmp_path, capsys):
    """Before, ``qad predict --onnx EXPORT --backend torch`` (the default's value, typed) ran the export and not the
    PyTorch checkpoint the flag asked for, exit 0; any other --backend beside --onnx was refused already."""
    out = tmp_path / "p.json"
    argv = ["predict", "--run", str(trained_run), "--data-root", str(tiny_root), "--onnx", str(tmp_path / "none"),
            "--out", str(out)]
    assert main([*argv, "--backend", "torch"]) == 2
    _one_line(capsys, "--onnx runs that export as it is: leave out --backend torch")
    assert not out.exists()
    assert main([*argv[:5], "--out", str(out)]) == 0 and out.is_file()  # no --onnx nor --backend: torch


def test_a_finished_distillation_resumed_is_left_as_it_is(distilling, tmp_path, capsys):  # noqa: F811
    """Before, ``qad distill --resume`` of a finished distillation printed nothing, published best/ again (a new
    .ckpt version) and copied its fine-tuning stage's run.json over the distillation's: one emptied to ``{}`` by
    hand replaced the good record, exit 0. A distillation killed after fine-tuning, before best/, still gets it."""
    done = tmp_path / "done"
    assert main(distilling(done, _checkpoint(tmp_path / "teacher"))) == 0
    (done / "finetune" / "run.json").write_text("{}")
    before = _snapshot(done)
    capsys.readouterr()
    assert main(["distill", "--resume", "--out", str(done), "--no-progress"]) == 0
    assert capsys.readouterr().out.strip() == f"distill: both stages finished before: nothing to train; run in {done}"
    assert _snapshot(done) == before and json.loads((done / "run.json").read_text())["stage"] == "distill"
    (done / "best").unlink()
    shutil.rmtree(done / ".ckpt")
    assert main(["distill", "--resume", "--out", str(done), "--no-progress"]) == 0
    student = done / "finetune" / "last" / "model.safetensors"          # no validation: its last/ is the student
    assert (done / "best" / "model.safetensors").read_bytes() == student.read_bytes()
