"""A run resolved once: ``RunPlan`` built from flags, from typed arguments and from a run folder (today's and one
written before the plan existed), resume conflicts checked on the plan, the finished flag of a run stopped by its time
budget or its plateau (re-entered: nothing done), and the library's refusal of a validation split without goals."""

from __future__ import annotations

import json
import types
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from qad.cli import main
from qad.errors import ConfigError, DataError
from qad.models import get_config
from qad.train.config import TrainConfig
from qad.train.plan import DistillPlan, FeatureFiles, ModelSource, RunPlan, plan_distill, plan_run
from qad.train.runs import RunResult, run, stage_done, train

TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=4, text_init=False, dropout=0.0, feat_dropout=0.0)


@pytest.fixture
def spec(tmp_path) -> str:
    path = tmp_path / "tiny.json"
    path.write_text(get_config("student", **TINY).to_json())
    return str(path)


def _recipe(**kw) -> TrainConfig:
    base = dict(iters=4, batch_size=3, lr=1e-3, warmup_iters=1, val_every=2, val_max_episodes=2, log_every=1,
                train_alg="imitation", max_steps=6, val_splits=("val_unseen",))
    return TrainConfig(**{**base, **kw})


def _state(run_dir: Path) -> dict:
    return json.loads((run_dir / "last" / "trainer_state.json").read_text())


def _subparser(name: str):
    from qad.cli import build_parser

    return build_parser()._subparsers._group_actions[0].choices[name]


# ------------------------------------------------------------------------------------------------ the plan itself
def test_the_plan_of_the_flags_names_the_model_its_source_the_recipe_and_the_data(tiny_root, tmp_path, spec):
    from qad.commands.train import train_plan

    views = tmp_path / "v.h5"
    views.write_bytes(b"")
    args = _subparser("train").parse_args(["--out", str(tmp_path / "run"), "--data-root", str(tiny_root),
                                           "--config", spec, "--iters", "7", "--lr", "0.01", "--view-features",
                                           str(views), "--val-every", "0"])
    plan = train_plan(args)
    assert isinstance(plan, RunPlan) and not plan.resume and plan.stage == "train"
    assert (plan.recipe.iters, plan.recipe.lr, plan.recipe.dataset) == (7, 0.01, "r2r")
    assert plan.model == ModelSource(spec=spec) and plan.model.kind == "file" and not plan.model.trained
    assert plan.data_root == tiny_root and plan.features == FeatureFiles(views, None, ())
    assert plan.text_encoder is None and plan.warnings == ()
    args = _subparser("train").parse_args(["--out", str(tmp_path / "run"), "--data-root", str(tiny_root)])
    plan = train_plan(args)                                   # no --config: the default preset, the command's iters
    assert plan.model.kind == "preset" and plan.model.name == "teacher-small" and plan.recipe.iters == 2000
    with pytest.raises(ConfigError, match="no-such-preset"):
        plan_run(tmp_path / "r", _recipe(), "no-such-preset", data_root=tiny_root)
    assert not (tmp_path / "r").exists()


def test_an_augmentations_files_and_a_recorded_mix(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    assert FeatureFiles.of([a, b]) == FeatureFiles(a, None, (a, b))
    assert FeatureFiles.of([a]) == FeatureFiles(a, None, ())
    recorded = FeatureFiles.recorded({"view_features": None, "view_feature_mix": [str(a), str(b)]})
    assert recorded == FeatureFiles(None, None, (a, b))
    assert FeatureFiles().over(recorded) == recorded                    # nothing given: the run's own
    assert FeatureFiles.of(b).over(recorded) == FeatureFiles(b, None, ())   # a file given replaces the mix


def test_a_plan_from_a_run_folder_written_before_the_plan_existed(tiny_root, tmp_path):
    """run.json and train_config.json as the code before the plan wrote them: the plan reads them as they are."""
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    saved = TrainConfig(iters=5, batch_size=2, lr=1e-3, seed=5)
    saved.save(run_dir / "train_config.json")
    views = tmp_path / "views.h5"
    (run_dir / "run.json").write_text(json.dumps({
        "stage": "pretrain", "data_root": str(tiny_root.resolve()), "dataset": "r2r", "config": "teacher-small",
        "init": None, "view_features": str(views), "object_features": None,
        "features_read": {"views": str(views), "objects": None}, "command": "qad pretrain ...",
        "started": "2026-12-01 10:00:00"}))
    plan = RunPlan.from_run(run_dir)
    assert plan.resume and plan.model.kind == "resume" and plan.model.checkpoint == run_dir / "last"
    assert plan.recipe == saved and plan.stage == "pretrain" and plan.data_root == tiny_root.resolve()
    assert plan.model.name == "teacher-small" and plan.features == FeatureFiles(views, None, ())
    moved = tmp_path / "moved.h5"
    assert RunPlan.from_run(run_dir, FeatureFiles.of(moved), "pretrain").features.views == moved
    # a resume conflict is a difference from the saved plan; the saved values themselves are none
    asked = {"lr": 0.1, "batch_size": 2, "seed": 0, "model": "teacher-small", "data_root": str(tiny_root),
             "train_splits": ["train"], "pretrain_tasks": {"mlm": 1.0}}
    assert plan.differences(asked) == ["lr", "seed", "pretrain_tasks"]
    with pytest.raises(ConfigError, match="no train_config.json"):
        RunPlan.from_run(tmp_path / "nothing")


def test_a_conflict_on_resume_is_refused_in_one_line_before_anything_is_read(tiny_root, tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    TrainConfig(iters=5, batch_size=2, seed=5).save(run_dir / "train_config.json")
    (run_dir / "run.json").write_text(json.dumps({"config": "teacher-small", "data_root": str(tiny_root)}))
    assert main(["train", "--resume", "--out", str(run_dir), "--seed", "0", "--batch-size", "2",
                 "--config", "teacher-small", "--time-budget", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seed" in err[0] and "--time-budget" in err[0], err
    assert "--batch-size" not in err[0] and "--config" not in err[0]
    assert sorted(p.name for p in run_dir.iterdir()) == ["run.json", "train_config.json"]
    from qad.commands.train import train_plan  # the saved values typed again: the saved plan

    argv = ["train", "--resume", "--out", str(run_dir), "--seed", "5", "--batch-size", "2", "--device", "cuda"]
    args = _subparser("train").parse_args(argv[1:])
    args.argv, args.command = argv, "train"
    assert train_plan(args, _subparser("train")) == RunPlan.from_run(run_dir, stage="train")


def test_a_resumed_distillation_trains_on_the_data_root_its_stages_recorded(tiny_root, tmp_path):
    out = tmp_path / "d"
    (out / "pretrain").mkdir(parents=True)
    (out / "pretrain" / "run.json").write_text(json.dumps({"data_root": str(tiny_root)}))
    plan = plan_distill(out, tmp_path / "teacher", "student-small", _recipe(), resume=True)
    assert plan.resume and plan.data_root == tiny_root


def test_init_brings_its_model_and_keeps_its_text_encoder(tiny_root, tmp_path):
    teacher = tmp_path / "teacher"
    (teacher / "best").mkdir(parents=True)
    (teacher / "best" / "model.safetensors").write_bytes(b"")
    (teacher / "best" / "config.json").write_text(get_config("teacher-small").to_json())
    plan = plan_run(tmp_path / "run", _recipe(), init=teacher, data_root=tiny_root)
    assert plan.model.kind == "init" and plan.model.checkpoint == teacher / "best" and plan.model.init == str(teacher)
    assert plan.model.config() == get_config("teacher-small")
    with pytest.raises(ConfigError, match="--text-encoder builds a fresh model"):
        plan_run(tmp_path / "run", _recipe(), init=teacher, data_root=tiny_root, text_encoder=str(tmp_path))


def test_a_distillations_stages_come_from_its_plan(tiny_root, tmp_path):
    plan = plan_distill(tmp_path / "d", tmp_path / "teacher", "student-small", _recipe(), _recipe(iters=2),
                        options={"distill_alpha": 0.3}, data_root=tiny_root)
    assert isinstance(plan, DistillPlan) and plan.student.kind == "preset"
    pre = plan.stage("pretrain")
    assert (pre.out, pre.stage, pre.recipe.iters, pre.model) == (tmp_path / "d" / "pretrain", "distill-pretrain", 2,
                                                                 plan.student)
    with pytest.raises(ConfigError, match="no checkpoint"):    # fine-tuning starts from the pretraining stage's
        plan.stage("finetune")
    with pytest.raises(ConfigError, match="distill options"):
        plan_distill(tmp_path / "d", tmp_path / "t", "student-small", _recipe(), options={"distill_alpha": 3})


# ------------------------------------------------------------------------- the validation splits, in the library
def test_the_library_refuses_a_validation_split_without_goals(tiny_root, tmp_path, spec):
    ann = tiny_root / "R2R" / "R2R_val_unseen.json"
    records = json.loads(ann.read_text())
    for record in records:
        record["path"] = record["path"][:1]
        record.pop("distance", None)
    ann.write_text(json.dumps(records))
    out = tmp_path / "run"
    for call in (lambda: plan_run(out, _recipe(), spec, data_root=tiny_root),
                 lambda: train(out, _recipe(), spec, tiny_root, progress=False)):
        with pytest.raises(DataError, match="split val_unseen.*cannot validate the run") as err:
            call()
        assert str(ann) in str(err.value) and "\n" not in str(err.value)
    assert not out.exists()
    plan_run(out, _recipe(val_every=0), spec, data_root=tiny_root)   # a run that never validates reads no goals


# ----------------------------------------------------------------------------------------- finished, and why
def test_a_run_stopped_by_its_time_budget_is_finished_and_re_entering_it_does_nothing(
        tiny_root, tmp_path, spec, monkeypatch, capsys):
    import qad.pipeline as pipeline
    import qad.train.trainer as trainer_module

    clock = {"now": 0.0}

    def tick() -> float:                                    # every clock reading is one more second
        clock["now"] += 1.0
        return clock["now"]

    monkeypatch.setattr(trainer_module, "time", types.SimpleNamespace(time=tick))
    out = tmp_path / "run"
    result = train(out, _recipe(iters=50, time_budget_s=6.0), spec, tiny_root, progress=False)
    assert isinstance(result, RunResult) and result.finished_by == "time_budget" and not result.finished_before
    state = _state(out)
    assert state["finished"] is True and state["finished_by"] == "time_budget" and state["iter"] < 50
    assert stage_done(out)
    before = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    capsys.readouterr()
    again = train(out, resume=True, progress=False)
    said = capsys.readouterr().out.strip().splitlines()
    assert len(said) == 1 and f"train: {state['iter']} iterations, finished before (time_budget)" in said[0]
    assert again.finished_before and again.iter == state["iter"] and again.best == state["best"]
    assert main(["train", "--resume", "--out", str(out), "--no-progress"]) == 0
    assert "finished before (time_budget): nothing to train" in capsys.readouterr().out
    logs = []
    pipeline.train_stage(out, logs.append, spec, _recipe(iters=50, time_budget_s=6.0), data_root=tiny_root)
    assert logs == [f"reusing {out}"]
    assert {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == before   # nothing written


def test_a_run_stopped_at_its_plateau_is_finished(tiny_root, tmp_path, spec, monkeypatch):
    import qad.train.trainer as trainer_module

    scores = iter([30.0, 40.0, 35.0, 39.0] + [20.0] * 20)   # best at the 2nd validation, then 2 without gain

    def fake_evaluate_split(model, data, split, **kwargs):
        sr = next(scores)
        return {"sr": sr, "spl": sr}, None, []

    monkeypatch.setattr(trainer_module, "evaluate_split", fake_evaluate_split)
    out = tmp_path / "run"
    result = train(out, _recipe(iters=40, val_every=1, patience=2), spec, tiny_root, progress=False)
    assert (result.iter, result.finished_by) == (4, "plateau")
    assert _state(out)["finished_by"] == "plateau" and stage_done(out)
    assert not [k for k in load_file(str(out / "last" / "optimizer.safetensors")) if k.startswith("state.")]
    assert train(out, resume=True, progress=False).finished_before


def test_a_last_checkpoint_older_than_the_flag_keeps_the_iterations_rule(tmp_path):
    (tmp_path / "last").mkdir()
    state = {"iter": 3, "train_config": {"iters": 5}}
    for at, done in ((3, False), (5, True)):
        (tmp_path / "last" / "trainer_state.json").write_text(json.dumps({**state, "iter": at}))
        assert stage_done(tmp_path) is done


# ---------------------------------------------------------------------------------------- an old run, resumed
def _dying(trainer):
    """A step that kills the run at its iteration 2 (after the checkpoint of ``checkpoint_every=2``)."""
    def step(batch, it):
        if it == 2:
            raise _Killed
        return trainer.finetune_step(batch, it)
    return step


class _Killed(Exception):
    pass


def test_an_old_run_folder_resumes_exactly_through_its_plan(tiny_root, tmp_path, spec):
    """A run stopped at iteration 2 of 4, its last/ as the code before the finished flag wrote it: resumed from its
    folder, it reaches the weights of the uninterrupted run."""
    recipe = _recipe(checkpoint_every=2)
    full = train(tmp_path / "full", recipe, spec, tiny_root, progress=False)
    assert full.finished_by == "iters" and _state(tmp_path / "full")["finished"] is True

    part = tmp_path / "part"
    with pytest.raises(_Killed):
        run(plan_run(part, recipe, spec, data_root=tiny_root), progress=False, step_factory=_dying)
    state = _state(part)
    assert state["iter"] == 2 and state.pop("finished") is False
    (part / "last" / "trainer_state.json").write_text(json.dumps(state))     # as an older qad wrote it
    assert not stage_done(part)
    resumed = run(RunPlan.from_run(part), progress=False)
    assert (resumed.iter, resumed.finished_by, resumed.finished_before) == (4, "iters", False)
    a, b = (load_file(str(tmp_path / name / "last" / "model.safetensors")) for name in ("full", "part"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert stage_done(part) and resumed.summary == {"iter": 4, "best": resumed.best, "seconds": resumed.seconds}


# ------------------------------------------------------------------------------------ the features of a resume
def test_a_resume_reads_the_feature_bytes_the_run_trained_on(tiny_root, tmp_path, spec, capsys):
    """run.json records each feature file's size and sha256; a resume given another file (other bytes) is refused
    in one line before anything is written, the same bytes moved elsewhere resume."""
    import h5py

    part = tmp_path / "part"
    with pytest.raises(_Killed):
        run(plan_run(part, _recipe(checkpoint_every=2), spec, data_root=tiny_root), progress=False,
            step_factory=_dying)
    info = json.loads((part / "run.json").read_text())
    views = Path(info["features_read"]["views"])
    digest = info["feature_digests"]["views"]
    assert digest["bytes"] == views.stat().st_size and len(digest["sha256"]) == 64
    assert info["feature_digests"]["objects"] is None and info["feature_digests"]["mix"] == []

    other = tmp_path / "other.h5"
    other.write_bytes(views.read_bytes())
    with h5py.File(other, "r+") as f:
        key = next(iter(f.keys()))
        f[key][0] = f[key][0] + 1.0
    before = (part / "last" / "trainer_state.json").read_bytes(), (part / "log.jsonl").read_bytes()
    capsys.readouterr()
    assert main(["train", "--resume", "--out", str(part), "--view-features", str(other), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is not the file this run trained on" in err
    assert str(other.resolve()) in err and str(views) in err and digest["sha256"][:12] in err
    assert ((part / "last" / "trainer_state.json").read_bytes(), (part / "log.jsonl").read_bytes()) == before

    moved = tmp_path / "moved.h5"
    moved.write_bytes(views.read_bytes())
    resumed = train(part, resume=True, view_features=moved, progress=False)
    assert resumed.iter == 4 and resumed.finished_by == "iters"
