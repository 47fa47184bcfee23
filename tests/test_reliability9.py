"""Reliability, ninth pass: the ninth hostile round's failures, one test per class (a distillation's teacher that
cannot teach its student, or that changed before a resume; run folders inside a run's checkpoints; the shipped
weights as an output and as a damaged input; a user's folder holding a run named ``teacher`` taken for a demo)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

import test_reliability3
from qad.cli import main
from qad.models import Navigator, get_config
from qad.train.rundir import check_not_a_record, output_kind
from test_reliability3 import _one_line, _snapshot, _train_args
from test_runplan import TINY

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "qad" / "demo_weights"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """``test_reliability3``'s tiny finished train run on the tiny root."""
    return test_reliability3.trained.__wrapped__(tmp_path_factory)


def _checkpoint(folder: Path, **changes) -> Path:
    """A checkpoint folder (config.json + model.safetensors, no run around it) of the tiny config with ``changes``:
    what ``qad distill --teacher`` takes as the shipped ``qad/demo_weights/teacher``."""
    import torch

    torch.manual_seed(len(folder.name))
    Navigator(get_config("student", **{**TINY, **changes})).save_pretrained(folder)
    return folder


@pytest.fixture
def distilling(tiny_root, tmp_path, monkeypatch):
    """``argv(out, teacher, *more)``: a tiny distillation's command line on the tiny root (student: the tiny config)."""
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    spec = tmp_path / "tiny.json"
    spec.write_text(get_config("student", **TINY).to_json())

    def argv(out: Path, teacher: Path, *more: str) -> list[str]:
        return ["distill", "--data-root", str(tiny_root), "--teacher", str(teacher), "--student-config", str(spec),
                "--iters", "2", "--pretrain-iters", "2", "--batch-size", "3", "--val-every", "0", "--no-progress",
                "--out", str(out), *more]

    return argv


# ------------------------------------------------------------------ a teacher that cannot teach its student
@pytest.mark.parametrize(
    "changes, needle, more",
    [
        (dict(num_local_queries=8), "give the student num_local_queries 8", ()),
        (dict(num_global_queries=2), "give the student num_global_queries 2", ()),
        (dict(img_feat_dim=512), "view features 512 wide and the student 768", ()),
        (dict(obj_feat_dim=32), "object features 32 wide and the student 384", ("--dataset", "reverie")),
        (dict(interaction="dense"), "the teacher has none (the dense variant)", ()),
        (dict(use_nqg=False), "the teacher has none (use_nqg false)", ()),
    ],
)
def test_a_teacher_that_cannot_teach_the_student_is_refused_before_any_stage(distilling, tmp_path, capsys, changes,
                                                                             needle, more):
    """Before, each was found inside the pretraining stage, its folder and records left behind: the query counts
    and the dense teacher as "use a QueryProjection or equal K" (no flag makes one) and "NTD needs ... queries", the
    other feature width as a ValueError traceback from the panorama batch. The student's widths are those it will
    read (a fresh student takes the object file's), so a teacher trained on the same files passes
    (``test_pipeline``'s SOON distillation)."""
    teacher = _checkpoint(tmp_path / "teacher", **changes)
    out = tmp_path / "student"
    assert main(distilling(out, teacher, *more)) == 2
    _one_line(capsys, f"--teacher {teacher}: ", needle)
    assert not out.exists()


def test_two_teachers_of_other_heading_rules_are_named_together(distilling, tmp_path, capsys):
    """Before, "the teacher learnt under the 'exact' heading rule ...: give the student heading_rule 'exact'", and
    that student was then refused for the other teacher's 'simulator'."""
    teacher, pre = _checkpoint(tmp_path / "teacher"), _checkpoint(tmp_path / "pre", heading_rule="exact")
    out = tmp_path / "student"
    assert main(distilling(out, teacher, "--pretrain-teacher", str(pre))) == 2
    _one_line(capsys, f"--teacher {teacher} learnt under the 'simulator' heading rule and --pretrain-teacher {pre} "
              "under 'exact'", "choose teachers of one heading rule")
    assert not out.exists()


def test_a_dense_teacher_still_teaches_by_policy_kl_alone(distilling, tmp_path):
    teacher = _checkpoint(tmp_path / "teacher", interaction="dense")
    out = tmp_path / "student"
    assert main(distilling(out, teacher, "--no-ntd", "--pretrain-iters", "0")) == 0
    assert (out / "best" / "model.safetensors").is_file()


# ------------------------------------------------------------------ the teachers a distillation recorded
def test_a_resumed_distillation_refuses_another_teacher_or_one_trained_further(distilling, tmp_path, capsys):
    """Before, ``qad distill --resume --teacher OTHER`` fine-tuned the student under OTHER while teachers.json
    named the first teacher; and a teacher run trained further (its best/ moved) taught the rest unnoticed."""
    teacher, other = _checkpoint(tmp_path / "teacher"), _checkpoint(tmp_path / "other")
    done = tmp_path / "done"
    assert main(distilling(done, teacher)) == 0
    record = json.loads((done / "teachers.json").read_text())
    weights = (teacher / "model.safetensors").read_bytes()
    assert record["sha256"]["finetune"] == record["sha256"]["pretrain"] == hashlib.sha256(weights).hexdigest()
    part = tmp_path / "part"                                           # stopped after pretraining
    shutil.copytree(done, part, symlinks=True)
    for name in ("finetune", "best", ".ckpt", "run.json", "train_config.json"):
        path = part / name
        path.unlink() if path.is_symlink() or path.is_file() else shutil.rmtree(path)
    before = _snapshot(part)
    assert main(["distill", "--resume", "--out", str(part), "--teacher", str(other), "--no-progress"]) == 2
    _one_line(capsys, f"--teacher {other}: is not the teacher this distillation recorded", str(teacher.absolute()))
    (teacher / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes())   # trained further
    assert main(["distill", "--resume", "--out", str(part), "--teacher", str(teacher), "--no-progress"]) == 2
    _one_line(capsys, f"--teacher {teacher}: its weights are not those this distillation recorded for its finetune",
              "records " + record["sha256"]["finetune"][:12])               # the stage still to run
    assert main(distilling(done, teacher)) == 2                         # a finished one re-entered: refused too
    _one_line(capsys, "its weights are not those")
    assert _snapshot(part) == before
    (teacher / "model.safetensors").write_bytes(weights)               # put back: it resumes
    assert main(["distill", "--resume", "--out", str(part), "--teacher", str(teacher), "--no-progress"]) == 0
    assert (part / "best" / "model.safetensors").is_file()


def test_a_pretraining_teacher_that_moved_after_its_stage_finished_does_not_stop_the_fine_tuning(distilling,
                                                                                                  tmp_path):
    teacher, pre = _checkpoint(tmp_path / "teacher"), _checkpoint(tmp_path / "pre")
    part = tmp_path / "part"
    assert main(distilling(part, teacher, "--pretrain-teacher", str(pre))) == 0
    for name in ("finetune", "best", ".ckpt", "run.json", "train_config.json"):   # stopped after pretraining
        path = part / name
        path.unlink() if path.is_symlink() or path.is_file() else shutil.rmtree(path)
    (pre / "model.safetensors").write_bytes((teacher / "model.safetensors").read_bytes())  # trained on since
    argv = ["distill", "--resume", "--out", str(part), "--teacher", str(teacher), "--pretrain-teacher", str(pre),
            "--no-progress"]
    assert main(argv) == 0 and (part / "best" / "model.safetensors").is_file()


def test_a_distillation_recorded_before_the_teacher_digests_is_kept_as_it_was(distilling, tmp_path, capsys):
    teacher = _checkpoint(tmp_path / "teacher")
    out = tmp_path / "student"
    assert main(distilling(out, teacher)) == 0
    older = {"pretrain": str(teacher.absolute()), "finetune": str(teacher.absolute())}
    (out / "teachers.json").write_text(json.dumps(older))
    capsys.readouterr()
    assert main(distilling(out, teacher)) == 0                         # the same settings: its own output
    assert "predates the teachers' weight digests" in capsys.readouterr().err   # said, never a silent pass
    assert json.loads((out / "teachers.json").read_text()) == older     # not given today's digests as its own
    assert main(distilling(out, _checkpoint(tmp_path / "other"))) == 2
    _one_line(capsys, "teachers.json differs in finetune")


@pytest.mark.parametrize("given", ["missing", "file"])
def test_a_teacher_that_is_no_folder_is_named_so(distilling, tmp_path, capsys, given):
    """Before, both read "no best/ checkpoint (best/model.safetensors); it has no checkpoint"."""
    teacher = _checkpoint(tmp_path / "teacher")
    named = tmp_path / "nothere" if given == "missing" else teacher / "model.safetensors"
    out = tmp_path / "student"
    assert main(distilling(out, named)) == 2
    _one_line(capsys, str(named), "no such folder" if given == "missing" else "is a file, not a run or a checkpoint")
    assert not out.exists()


# ------------------------------------------------------------------ run folders inside a run's checkpoints
@pytest.mark.parametrize("command", ["train", "pretrain", "distill"])
@pytest.mark.parametrize("inside", ["best/new", ".ckpt/new", "last/a/b"])
def test_a_run_folder_inside_a_runs_checkpoints_is_refused(trained, tmp_path, capsys, command, inside):
    """Before, ``qad train/pretrain/distill --out RUN/best/x`` trained into the run's checkpoint folder, which qad
    replaces whole at the run's next save (the new run went with it); file outputs were refused there already."""
    root, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    before = _snapshot(copy)
    out = copy / inside
    argv = _train_args(root, tmp_path, out)                             # writes tmp_path/tiny.json
    if command != "train":
        argv = [command, "--data-root", str(root), "--iters", "2", "--no-progress", "--out", str(out)]
        argv += (["--config", str(tmp_path / "tiny.json")] if command == "pretrain" else
                 ["--teacher", str(run), "--student-config", str(tmp_path / "tiny.json"), "--pretrain-iters", "0"])
    assert main(argv) == 2
    _one_line(capsys, f"--out {out}: lies in ", "each replaced whole at its next save")
    assert _snapshot(copy) == before


# ------------------------------------------------------------------ the shipped weights
@pytest.fixture
def shipped(tmp_path) -> Path:
    """A copy of the shipped demo weights (MANIFEST.json and the three checkpoint folders)."""
    copy = tmp_path / "weights"
    shutil.copytree(SHIPPED, copy)
    return copy


def test_the_shipped_weights_are_no_output(shipped, tiny_root, tmp_path, capsys):
    """Before, ``qad predict --out qad/demo_weights/MANIFEST.json`` replaced the manifest with predictions (the demo
    then refused its own weights), and ``qad features build --out qad/demo_weights`` wrote views.h5 there."""
    assert output_kind(shipped) == "weights"
    before = _snapshot(shipped)
    assert main(["features", "build", "--data-root", str(tiny_root), "--out", str(shipped)]) == 2
    _one_line(capsys, "holds a qad weights output, not a features one")
    teacher = shipped / "teacher"
    preds = ["baseline", "--agent", "stop", "--data-root", str(tiny_root)]
    for argv, out in [
        (preds, shipped / "MANIFEST.json"),
        (preds, teacher / "log.jsonl"),
        (preds, shipped / "stop.json"),                                  # new files and folders in them too
        (["viz", "curves", "--log", str(teacher / "log.jsonl")], teacher / "curves.png"),
        (["export", "onnx", "--run", str(teacher)], teacher / "onnx"),
        (["distill", "--teacher", str(teacher), "--data-root", str(tiny_root), "--iters", "2", "--no-progress"],
         teacher / "student"),
    ]:
        assert main([*argv, "--out", str(out)]) == 2
        _one_line(capsys, f"--out {out}: lies in {shipped.resolve()}", "shipped weights (read, never written)")
    assert _snapshot(shipped) == before and sorted(p.name for p in teacher.iterdir()) == [
        "config.json", "log.jsonl", "model.safetensors"]


def test_a_device_named_as_an_input_file_is_refused_before_it_is_read(tiny_root, tmp_path, capsys):
    """Before, ``qad evaluate --preds /dev/zero`` read the device until memory ran out (the kernel killed it)."""
    from qad.data.annotations import read_jsonl
    from qad.errors import DataError

    assert main(["evaluate", "--data-root", str(tiny_root), "--split", "val_unseen", "--preds", "/dev/null"]) == 2
    _one_line(capsys, "/dev/null: is a device, not a file")
    split = tiny_root / "R2R" / "R2R_val_unseen.json"                  # an annotation file linked to one
    split.unlink()
    split.symlink_to("/dev/null")
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(tmp_path / "p.json")]) == 2
    _one_line(capsys, f"{split}: is a device, not a file")
    with pytest.raises(DataError, match="is a device"):                 # the JSON-lines reader (RxR, SOON, logs)
        read_jsonl(Path("/dev/null"))


def test_a_changed_byte_in_a_shipped_checkpoint_is_refused_where_it_is_loaded(shipped, tiny_root, tmp_path, capsys):
    """Before, ``qad predict --run qad/demo_weights/student`` (or ``--teacher qad/demo_weights/teacher``) loaded a
    flipped byte that still read as a finite weight: only ``qad demo`` checked the manifest."""
    from qad.errors import DataError
    from qad.models.io import check_digests

    check_digests(shipped / "student")                                  # as shipped: loads
    weights = shipped / "student" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01
    weights.write_bytes(bytes(data))
    with pytest.raises(DataError, match="MANIFEST.json records"):
        check_digests(shipped / "student")
    out = tmp_path / "p.json"
    assert main(["predict", "--run", str(shipped / "student"), "--data-root", str(tiny_root), "--out", str(out)]) == 2
    _one_line(capsys, str(weights), "changed since it was saved", "MANIFEST.json records")
    assert not out.exists()
    (shipped / "MANIFEST.json").write_text("[1, 2]")                    # no manifest of files: nothing to check
    check_digests(shipped / "student")


# ------------------------------------------------------------------ what is a demo
def test_a_users_folder_holding_a_run_named_teacher_is_no_demo(trained, tiny_root, tmp_path, capsys):
    """The README's own layout (``runs/teacher``, ``runs/student``) read as a demo: ``qad demo --out runs`` was
    accepted into it, and a file of the user's there (``runs/scores.json``) could not be written again ("a file of
    the qad demo output runs")."""
    _, run = trained
    runs = tmp_path / "runs"
    shutil.copytree(run, runs / "teacher", symlinks=True)
    scores = runs / "scores.json"
    scores.write_text("[]")
    assert output_kind(runs) is None
    check_not_a_record(scores)                                           # the user's own file: theirs to replace
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(scores)]) == 0
    assert json.loads(scores.read_text())                                # written again
    capsys.readouterr()
    assert main(["demo", "--out", str(runs), "--no-progress"]) == 2
    _one_line(capsys, "not empty and not a qad demo output")
    demo = tmp_path / "demo"                                             # a demo stopped in its teacher stage
    (demo / "teacher").mkdir(parents=True)
    (demo / "teacher" / "run.json").write_text(json.dumps({"stage": "train", "config": "demo-teacher"}))
    assert output_kind(demo) == "demo"
    shipped_demo = tmp_path / "shipped-demo"                             # one stopped after its predictions
    (shipped_demo / "preds").mkdir(parents=True)
    (shipped_demo / "preds" / "student-alone.json").write_text("[]")
    assert output_kind(shipped_demo) == "demo"


def test_a_distillations_stages_record_is_no_output(tmp_path):
    """Before, ``--out DISTILL/distill_stages.json`` was refused only when the folder above looked like a demo,
    with that as its reason; elsewhere it was replaced (and with it what ``--resume`` plans from)."""
    folder = tmp_path / "student"
    folder.mkdir()
    (folder / "teachers.json").write_text("{}")
    (folder / "distill_stages.json").write_text("{}")
    with pytest.raises(Exception, match="is a record of the qad distill output"):
        check_not_a_record(folder / "distill_stages.json")


# ------------------------------------------------------------------ lists of names given twice
def test_a_validation_split_or_an_ntd_branch_given_twice_is_refused(distilling, tmp_path, capsys):
    """Before, ``"val_splits": ["val_unseen", "val_unseen"]`` validated the split twice at every validation (twice
    the time, its predictions written twice), and ``--branches local local`` counted the local NTD twice: another
    objective than the paper's, recorded as if it were one branch list among others."""
    from qad.errors import ConfigError
    from qad.train.config import TrainConfig

    with pytest.raises(ConfigError, match=r"val_splits \["):
        TrainConfig(val_splits=("val_unseen", "val_unseen"))
    with pytest.raises(ConfigError, match="each given once"):
        TrainConfig(ntd_branches=("local", "local"))
    TrainConfig(val_splits=("val_seen", "val_unseen"), ntd_branches=("global", "local"))
    out = tmp_path / "student"
    assert main(distilling(out, _checkpoint(tmp_path / "teacher"), "--branches", "local", "local")) == 2
    _one_line(capsys, 'ntd_branches ["local", "local"]', "each given once")
    assert not out.exists()


# ------------------------------------------------------------------ an ONNX export and the run it is said to be
def test_predict_with_an_export_of_another_model_is_refused(tiny_root, tmp_path, capsys, monkeypatch):
    """Before, ``qad predict --run RUN --onnx EXPORT`` drove whatever EXPORT held and reported its SR as RUN's: the
    demo student's export under a tiny distillation's name scored 29.63 "for" it, with exit 0."""
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    one, other = _checkpoint(tmp_path / "one"), _checkpoint(tmp_path / "other")
    export = tmp_path / "onnx"
    assert main(["export", "onnx", "--run", str(one), "--out", str(export)]) == 0
    meta = json.loads((export / "onnx_export.json").read_text())
    assert meta["source_sha256"] == hashlib.sha256((one / "model.safetensors").read_bytes()).hexdigest()
    capsys.readouterr()
    preds = tmp_path / "p.json"

    def predict(run: Path) -> int:
        return main(["predict", "--run", str(run), "--onnx", str(export), "--data-root", str(tiny_root), "--split",
                     "val_unseen", "--out", str(preds)])

    assert predict(other) == 2
    _one_line(capsys, f"--onnx {export}: an export of other weights", f"than {other}")
    assert not preds.exists()
    assert predict(one) == 0 and preds.is_file()
    preds.unlink()
    del meta["source_sha256"]                                           # an export made before the digest
    (export / "onnx_export.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert predict(_checkpoint(tmp_path / "wide", hidden_size=64)) == 2
    _one_line(capsys, "an export of another model config than")
    assert predict(other) == 0
    assert "records no digest of the weights it came from (older qad): not checked" in capsys.readouterr().err


def test_a_run_folder_that_is_a_dangling_link_is_named_so(trained, tmp_path, capsys):
    """Before: "cannot create the directory (File exists)", of a folder that does not exist."""
    root, _ = trained
    out = tmp_path / "run"
    out.symlink_to(tmp_path / "gone")
    assert main(_train_args(root, tmp_path, out)) == 2
    _one_line(capsys, f"--out {out}: a link to {tmp_path / 'gone'}, which does not exist")
    assert out.is_symlink() and not (tmp_path / "gone").exists()


def test_viz_learning_names_the_run_that_logged_no_such_validation_before_any_line(trained, tmp_path, capsys):
    """Before, ``--metric nope`` printed "a: best nope nan at iteration 2" and then refused; a run without that
    validation was named "<curve>"."""
    _, run = trained
    out = tmp_path / "learning.png"
    assert main(["viz", "learning", "--run", f"a={run}", "--metric", "nope", "--out", str(out)]) == 2
    _one_line(capsys, f"--run a={run} (--metric): no validation logged nope")
    assert main(["viz", "learning", "--run", f"a={run}", "--select", "nope", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert f"qad: error: --run a={run}: no validation logged nope" in captured.err and not captured.out
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["evaluate", "--preds", "p.json", "--out", ""],                    # before: nothing written, exit 0
    ["baseline", "--agent", "stop", "--out", ""],                      # before: "--out .: holds ..."
    ["train", "--out", ""],                                            # before: "--out .: is a folder that ..."
    ["distill", "--teacher", "", "--out", "s"],                        # before: ".: no best/ checkpoint"
    ["train", "--config", "", "--out", "r"],
    ["train", "--view-features", "", "--out", "r"],
])
def test_an_empty_name_for_a_file_or_folder_is_refused(tmp_path, capsys, monkeypatch, argv):
    """``--out "$OUT"`` with OUT unset: an empty name was read as ``.`` or as no --out at all."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--data-root", str(tmp_path / "nowhere")])       # no world built, whatever happens
    assert exit_.value.code == 2
    flag = next(a for a, b in zip(argv, argv[1:]) if b == "")
    _one_line(capsys, f"argument {flag}: an empty name")
    assert list(tmp_path.iterdir()) == []
