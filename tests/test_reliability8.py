"""Reliability, eighth pass: the seventh's leftovers (a resume reads the annotation and connectivity bytes it trained
on, as it reads its feature files'; one sha256 for checkpoints, shipped weights and run records), then the
eighth hostile round's failures, one test per class."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import conftest
from qad.cli import main
from test_reliability3 import _one_line, _snapshot
from test_runplan import TINY, _dying, _Killed, _recipe


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A tiny run on the tiny root stopped at iteration 2 of 4 (its last/ at 2): what a resume continues."""
    from qad.models import get_config
    from qad.train.plan import plan_run
    from qad.train.runs import run

    base = tmp_path_factory.mktemp("killed")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("QAD_CACHE", str(base / "cache"))
        root = conftest.tiny_root.__wrapped__(base)
        spec = base / "tiny.json"
        spec.write_text(get_config("student", **TINY).to_json())
        part = base / "part"
        with pytest.raises(_Killed):
            run(plan_run(part, _recipe(checkpoint_every=2), str(spec), data_root=root), progress=False,
                step_factory=_dying)
    return base, root, part


def _copy(killed, tmp_path, monkeypatch) -> tuple[Path, Path]:
    """A copy of the killed run and of its root (the copy's run.json names the copied root)."""
    base, root, part = killed
    monkeypatch.setenv("QAD_CACHE", str(base / "cache"))
    new_root, run = tmp_path / "root", tmp_path / "part"
    shutil.copytree(root, new_root)
    shutil.copytree(part, run, symlinks=True)
    info = json.loads((run / "run.json").read_text())
    text = json.dumps(info).replace(str(root), str(new_root))
    (run / "run.json").write_text(text)
    return new_root, run


# ------------------------------------------------------------------ the seventh pass's leftovers
def test_run_json_records_the_annotation_and_connectivity_files_it_read(killed):
    _, root, part = killed
    info = json.loads((part / "run.json").read_text())
    splits = info["annotation_digests"]
    assert list(splits) == ["train", "val_unseen"]                     # the recipe's entries, as given
    assert splits["train"]["file"] == str((root / "R2R" / "R2R_train.json").resolve())
    assert splits["train"]["bytes"] == (root / "R2R" / "R2R_train.json").stat().st_size
    scans = info["connectivity_digests"]
    assert list(scans) == ["scanA", "scanB"]                           # the scans of its episodes
    assert scans["scanB"]["file"] == str((root / "connectivity" / "scanB_connectivity.json").resolve())
    assert all(len(d["sha256"]) == 64 for d in [*splits.values(), *scans.values()])


@pytest.mark.parametrize("changed", ["annotation", "connectivity"])
def test_a_resume_refuses_annotations_or_graphs_that_changed(killed, tmp_path, monkeypatch, capsys, changed):
    """Before, a resume re-read the annotation and connectivity files as they were now: a run trained its second
    half on other episodes (or other distances) and said nothing."""
    root, run = _copy(killed, tmp_path, monkeypatch)
    if changed == "annotation":
        target = root / "R2R" / "R2R_train.json"
        records = json.loads(target.read_text())
        records[0]["instructions"][0] = "walk somewhere else entirely"
        needle = "the annotation file of train, "
    else:
        target = root / "connectivity" / "scanB_connectivity.json"
        records = json.loads(target.read_text())
        records[2]["pose"][3] = 3.5                                    # b2 moved: other distances
        needle = "the connectivity file of scan scanB, "
    target.write_text(json.dumps(records))
    before = _snapshot(run)
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    line = _one_line(capsys, needle, str(target.resolve()), "is not the file this run trained on", "put that file back")
    assert "Traceback" not in line
    assert _snapshot(run) == before


@pytest.mark.parametrize("damage", ["annotation_digests", "connectivity_digests"])
def test_a_damaged_input_digest_is_refused_on_resume(killed, tmp_path, monkeypatch, capsys, damage):
    _, run = _copy(killed, tmp_path, monkeypatch)
    info = json.loads((run / "run.json").read_text())
    key = next(iter(info[damage]))
    info[damage][key] = "x"
    (run / "run.json").write_text(json.dumps(info))
    before = _snapshot(run)
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    _one_line(capsys, str(run / "run.json"), f"{damage} {key}: not a digest record")
    assert _snapshot(run) == before


def test_a_run_recorded_before_the_input_digests_is_said_not_checked(killed, tmp_path, monkeypatch, capsys):
    from qad.train.data import load_data
    from qad.train.plan import RunPlan
    from qad.train.runs import check_same_inputs

    root, run = _copy(killed, tmp_path, monkeypatch)
    info = json.loads((run / "run.json").read_text())
    del info["annotation_digests"], info["connectivity_digests"]
    (run / "run.json").write_text(json.dumps(info))
    plan = RunPlan.from_run(run)
    data = load_data(root, "r2r", ["train", "val_unseen"], progress=False)
    capsys.readouterr()
    check_same_inputs(plan, data)
    err = capsys.readouterr().err
    assert "records no connectivity or annotation digests (older qad)" in err and len(err.splitlines()) == 1
    del info["feature_digests"]
    (run / "run.json").write_text(json.dumps(info))
    check_same_inputs(plan, data)
    assert "records no connectivity, annotation or feature digests" in capsys.readouterr().err


def test_one_sha256_for_checkpoints_shipped_weights_and_run_records():
    import qad.models.io
    import qad.shipped
    import qad.train.checkpoint
    from qad import paths

    assert not hasattr(qad.shipped, "sha256")
    assert qad.models.io.file_sha256 is paths.file_sha256 is qad.train.checkpoint.file_sha256


# ------------------------------------------------------------------ the eighth pass's hostile round
def _finished_copy(killed, tmp_path, monkeypatch) -> tuple[Path, Path]:
    """A copy of the killed run whose last/ says it finished (as a run of 2 iterations would)."""
    _, run = _copy(killed, tmp_path, monkeypatch)
    state_file = run / "last" / "trainer_state.json"
    state = json.loads(state_file.read_text())
    state.update(finished=True, finished_by="iters")
    state["train_config"]["iters"] = 2
    state_file.write_text(json.dumps(state))
    return run, state_file


@pytest.mark.parametrize("field, value, needle", [
    ("best", {"iter": -1, "score": [0.0, 0.0], "metrics": {"sr": 0.0}}, "best {'iter': -1"),
    ("best", "x", "best 'x': expected null or {iter, score, metrics} of an iteration in [0, 2]"),
    ("best", {"iter": 2, "score": [0.0], "metrics": "x"}, "expected null or {iter, score, metrics}"),
    ("iter", 10 ** 6, "iter 1000000: more than the 2 iterations its train_config runs"),
    ("finished_by", "magic", "finished_by 'magic': expected null or one of iters, time_budget, plateau"),
    ("finished", "no", "finished 'no': expected true or false"),
])
def test_a_finished_runs_trainer_state_is_typed_before_its_line_is_printed(killed, tmp_path, monkeypatch, capsys,
                                                                           field, value, needle):
    """Before, a finished run's line said "best at iter -1", "1000000 iterations" (of a run of 2) and "finished
    before (magic)"; a best of a string or of string metrics was a traceback; "finished": "no" read as finished."""
    from qad.errors import DataError
    from qad.train.runs import stage_done

    run, state_file = _finished_copy(killed, tmp_path, monkeypatch)
    state = json.loads(state_file.read_text())
    state[field] = value
    state_file.write_text(json.dumps(state))
    before = _snapshot(run)
    capsys.readouterr()
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    _one_line(capsys, str(state_file), needle)
    assert _snapshot(run) == before
    with pytest.raises(DataError) as refused:                          # a distillation's stage is never skipped
        stage_done(run)
    assert needle in str(refused.value)


def test_the_finished_reasons_are_the_trainers():
    from qad.train.checkpoint import FINISHED_REASONS
    from qad.train.trainer import FINISHED_BY

    assert FINISHED_REASONS == FINISHED_BY


def test_a_finished_run_still_prints_its_line(killed, tmp_path, monkeypatch, capsys):
    run, _ = _finished_copy(killed, tmp_path, monkeypatch)
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 0
    assert "train: 2 iterations, finished before (iters): nothing to train" in capsys.readouterr().out


def test_a_viewpoint_id_with_an_invisible_character_is_named_in_the_graph(tiny_root, tmp_path, capsys):
    """Before, an image_id "b2" + a zero-width space was "viewpoint b2 is not in scan scanB", blaming the annotation
    file for what the graph held and no one could see."""
    path = tiny_root / "connectivity" / "scanB_connectivity.json"
    records = json.loads(path.read_text())
    records[2]["image_id"] = "b2\u200b"
    path.write_text(json.dumps(records))
    out = tmp_path / "o.json"
    assert main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--split", "val_unseen", "--out",
                 str(out)]) == 2
    line = _one_line(capsys, str(path), "image_id holds a control character or an invisible one", "b2\\u200b")
    assert "\u200b" not in line and not out.exists()


def test_predict_refuses_a_folder_that_is_not_a_run_before_any_world_is_built(tmp_path, capsys, monkeypatch):
    """Before, `qad predict --run DIR` of a folder without a checkpoint (and no --data-root) built the built-in world
    (minutes) and only then said "no checkpoint"."""
    import qad.data.world

    def must_not_build(*args, **kwargs):
        raise AssertionError("the built-in world was built")

    monkeypatch.setattr(qad.data.world, "default_world_root", must_not_build)
    folder = tmp_path / "not-a-run"
    folder.mkdir()
    assert main(["predict", "--run", str(folder), "--out", str(tmp_path / "p.json")]) == 2
    _one_line(capsys, str(folder), "no checkpoint")
    assert not (tmp_path / "p.json").exists()


@pytest.mark.parametrize("field, value", [("data_root", ""), ("data_root", "tiny_root"),
                                          ("view_features", ""), ("view_features", "features/views.h5")])
def test_a_run_record_of_an_empty_or_relative_path_is_refused(killed, tmp_path, monkeypatch, capsys, field, value):
    """Before, `"data_root": ""` in run.json read as "not recorded": `qad predict` scored the run on the built-in world
    with exit 0; a relative one was read from wherever the command ran ("tiny_root/connectivity: no connectivity/
    folder", not naming run.json)."""
    _, run = _copy(killed, tmp_path, monkeypatch)
    info = json.loads((run / "run.json").read_text())
    info[field] = value
    (run / "run.json").write_text(json.dumps(info))
    out = tmp_path / "p.json"
    assert main(["predict", "--run", str(run), "--split", "val_unseen", "--out", str(out)]) == 2
    _one_line(capsys, str(run / "run.json"), f"{field} {json.dumps(value)}", "an absolute path")
    assert not out.exists()
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    _one_line(capsys, str(run / "run.json"), field)


def test_a_device_that_is_not_there_is_one_line(killed, tmp_path, capsys):
    """Before, `qad predict --device banana` and `qad train --device banana` were RuntimeError tracebacks, `qad
    predict --device cuda` on a machine without CUDA an AssertionError traceback, and `qad baseline --device banana`
    was taken without a word; `qad export onnx --opset 99` was a RuntimeError traceback."""
    import torch

    _, root, part = killed
    out = tmp_path / "p.json"
    for argv in (["predict", "--run", str(part), "--out", str(out)],
                 ["baseline", "--agent", "random", "--data-root", str(root), "--out", str(out)],
                 ["train", "--data-root", str(root), "--out", str(tmp_path / "run")]):
        with pytest.raises(SystemExit) as refused:                     # argparse's exit
            main([*argv, "--device", "banana"])
        assert refused.value.code == 2
        _one_line(capsys, "argument --device: 'banana': expected cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        assert main(["predict", "--run", str(part), "--out", str(out), "--device", "cuda:1"]) == 2
        _one_line(capsys, "--device cuda:1: no CUDA device is available")
    assert main(["export", "onnx", "--run", str(part), "--out", str(tmp_path / "onnx"), "--opset", "99"]) == 2
    _one_line(capsys, "--opset 99: torch", "exports opsets 16 to")
    assert not out.exists() and not (tmp_path / "run").exists() and not (tmp_path / "onnx").exists()


def test_a_resumed_distillation_plans_its_stages_as_it_recorded_them(tiny_root, tmp_path):
    """Before, `qad distill --resume` (which takes no --student-config nor --pretrain-iters) planned the stages from
    the flags' defaults: a distillation made with --pretrain-iters 0 and its own student config, stopped in
    fine-tuning, started a pretraining stage of student-small on resume (and stopped on the query shapes)."""
    from qad.train.config import TrainConfig
    from qad.train.plan import plan_distill

    out = tmp_path / "student"
    mine = tmp_path / "tiny.json"
    recipe = TrainConfig(iters=4, batch_size=3, val_splits=("val_unseen",))
    (out / "finetune").mkdir(parents=True)
    recipe.save(out / "finetune" / "train_config.json")
    (out / "finetune" / "run.json").write_text(json.dumps({"stage": "distill", "data_root": str(tiny_root),
                                                           "config": str(mine)}))
    from qad.models import get_config

    mine.write_text(get_config("student", **TINY).to_json())
    defaults = TrainConfig()
    plan = plan_distill(out, tmp_path / "teacher", "student-small", defaults, defaults, resume=True)
    assert plan.student.spec == str(mine) and plan.pretrain is None and plan.finetune.iters == 4
    (out / "pretrain").mkdir()                                         # stopped in pretraining instead
    recipe.save(out / "pretrain" / "train_config.json")
    (out / "pretrain" / "run.json").write_text((out / "finetune" / "run.json").read_text())
    shutil.rmtree(out / "finetune")
    plan = plan_distill(out, tmp_path / "teacher", "student-small", defaults, defaults, resume=True)
    assert plan.student.spec == str(mine) and plan.pretrain is not None and plan.pretrain.iters == 4


def test_a_distillation_stopped_before_its_fine_tuning_resumes_into_the_recipe_it_planned(tiny_root, tmp_path,
                                                                                          capsys):
    """Before, a distillation killed in pretraining planned its fine-tuning on --resume from the flags' defaults (the
    resume command takes none): its first command's recipe is recorded in distill_stages.json before any stage."""
    from qad.models import get_config
    from qad.train.config import TrainConfig
    from qad.train.plan import DISTILL_STAGES, distill_stages_record, plan_distill

    out, mine = tmp_path / "student", tmp_path / "tiny.json"
    mine.write_text(get_config("student", **TINY).to_json())
    finetune = TrainConfig(iters=7, lr=3e-4, val_every=2, batch_size=3, seed=5, patience=2, val_splits=("val_unseen",))
    pretrain = TrainConfig(iters=2, batch_size=3, val_splits=("val_unseen",))
    out.mkdir()
    (out / DISTILL_STAGES).write_text(json.dumps(distill_stages_record(str(mine), finetune, pretrain)))
    defaults = TrainConfig()
    plan = plan_distill(out, tmp_path / "teacher", "student-small", defaults, defaults, data_root=tiny_root,
                        resume=True)                                # killed before any stage had started
    assert plan.student.spec == str(mine) and plan.finetune == finetune and plan.pretrain == pretrain
    (out / "pretrain").mkdir()                                      # killed in pretraining
    pretrain.save(out / "pretrain" / "train_config.json")
    (out / "pretrain" / "run.json").write_text(json.dumps({"stage": "distill-pretrain", "data_root": str(tiny_root),
                                                           "config": str(mine)}))
    plan = plan_distill(out, tmp_path / "teacher", "student-small", defaults, defaults, resume=True)
    assert plan.finetune == finetune and plan.pretrain == pretrain and capsys.readouterr().err == ""
    (out / DISTILL_STAGES).unlink()                                 # one recorded before the stages were
    plan = plan_distill(out, tmp_path / "teacher", "student-small", defaults, defaults, resume=True)
    assert plan.finetune == defaults
    assert "fine-tuning stage has not started and was not recorded" in capsys.readouterr().err
    (out / DISTILL_STAGES).write_text(json.dumps({"student": "", "finetune": []}))
    with pytest.raises(Exception, match="not a distillation's stages"):
        plan_distill(out, tmp_path / "teacher", "student-small", defaults, defaults, resume=True)
