"""Every bad input refused in one line: config fields (types from the annotations, declared ranges and choices),
numeric flags (argparse types), conflicting flags, checkpoints named but missing, `qad world build --out` over a
folder that is not a world, and the `qad models` listing that `qad train --help` points to.

Each refused command exits with code 2 and one stderr line naming the field or flag, before any data is read
(the data root given is the tiny one, and nothing is written)."""

from __future__ import annotations

import json
import math
import re

import pytest

from qad.cli import main
from qad.errors import ConfigError
from qad.models.config import CONFIG_RULES, PRESETS, NavigatorConfig, get_config
from qad.schema import check_dict, check_fields, field_types, type_ok
from qad.train.config import TRAIN_PRESETS, TRAIN_RULES, TrainConfig


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def refused(argv, capsys) -> str:
    """Run qad in-process; it must exit 2 (returned or via argparse's SystemExit) with one stderr line."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    assert code == 2, argv
    return one_line(capsys.readouterr().err)


def snapshot(folder):
    """Every file under ``folder`` with its bytes (to show nothing on disk changed)."""
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None for p in sorted(folder.rglob("*"))}


# --- the schema itself ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("value,tp,ok", [
    (True, bool, True), (1, bool, False), ("no", bool, False),
    (3, int, True), (True, int, False), (3.0, int, False), ("2", int, False),
    (0.1, float, True), (1, float, True), (math.nan, float, False), (math.inf, float, False), ("0.1", float, False),
    (False, float, False),
    (["a", "b"], tuple[str, ...], True), (("a",), tuple[str, ...], True), ("ab", tuple[str, ...], False),
    ([1], tuple[str, ...], False),
    ({"mlm": 1.0, "sap": 2}, dict[str, float], True), ({"mlm": "1"}, dict[str, float], False),
    (["mlm"], dict[str, float], False),
    (None, int | None, True), (4, int | None, True), ("4", int | None, False), (None, int, False),
    ("auto", bool | str, True), (1, bool | str, False),
])
def test_annotated_types(value, tp, ok):
    assert type_ok(value, tp) is ok


def test_every_rule_names_a_field():
    assert set(CONFIG_RULES) <= set(field_types(NavigatorConfig))
    assert set(TRAIN_RULES) <= set(field_types(TrainConfig))


def test_presets_validate_and_a_valid_config_round_trips(tmp_path):
    for name in PRESETS:
        cfg = get_config(name)
        check_fields(cfg, CONFIG_RULES)
        path = tmp_path / f"{name}.json"
        path.write_text(cfg.to_json())
        assert NavigatorConfig.from_json_file(path) == cfg
    for name, options in TRAIN_PRESETS.items():
        cfg = TrainConfig.from_dict(options, name)
        path = tmp_path / f"{name}-train.json"
        cfg.save(path)
        again = TrainConfig.load(path)
        assert again == cfg and isinstance(again.val_splits, tuple)
        check_fields(again, TRAIN_RULES)
    check_fields(TrainConfig(), TRAIN_RULES)                                   # the defaults pass their own rules


@pytest.mark.parametrize("field,value", [
    ("use_nqg", "no"), ("dropout", "0.1"), ("dropout", 1.0), ("feat_dropout", -0.1), ("hidden_size", True),
    ("num_heads", 0), ("pano_layers", -1), ("interaction", "sparse"), ("state_pooling", "max"),
    ("text_encoder", 3), ("max_steps", 2.5),
])
def test_a_bad_model_config_field_is_refused_naming_the_file(tiny_root, tmp_path, capsys, field, value):
    cfg = tmp_path / "model.json"
    cfg.write_text(json.dumps({**get_config("student-small").to_dict(), field: value}))
    run = tmp_path / "run"
    line = refused(["train", "--data-root", str(tiny_root), "--config", str(cfg), "--out", str(run)], capsys)
    assert str(cfg) in line and field in line and json.dumps(value) in line and "expected" in line
    assert not run.exists()
    with pytest.raises(ConfigError, match=field):
        NavigatorConfig.from_dict({field: value})
    with pytest.raises(ConfigError, match=field):
        get_config("teacher").replace(**{field: value})


@pytest.mark.parametrize("field,value", [
    ("val_splits", "val_unseen"), ("train_splits", "train"), ("train_alg", "foo"), ("max_steps", 0),
    ("batch_size", "2"), ("batch_size", 0), ("iters", -5), ("lr", -1), ("lr", 0), ("distill_alpha", 5),
    ("val_max_episodes", 0), ("time_budget_s", -1), ("optimizer", "adam"), ("ntd_weighting", "softmax"),
    ("distill_method", "kd"), ("val_subset", "random"), ("ntd_branches", ["local", "up"]),
    ("pretrain_tasks", {"mlm": 1, "xyz": 1}), ("pretrain_tasks", {"mlm": -1}), ("amp_cpu", "yes"), ("seed", -1),
    ("blind", 1), ("max_nonfinite_steps", 0), ("ema_decay", 1.0), ("dagger_expert_prob", 2), ("mask_prob", 0),
    ("log_every", 0), ("dataset", "xyz"),
])
def test_a_bad_training_option_is_refused_naming_the_file(tiny_root, tmp_path, capsys, field, value):
    options = tmp_path / "train.json"
    options.write_text(json.dumps({field: value}))
    run = tmp_path / "run"
    line = refused(["train", "--data-root", str(tiny_root), "--train-config", str(options), "--out", str(run)],
                   capsys)
    assert str(options) in line and field in line and "expected" in line
    assert not run.exists()
    with pytest.raises(ConfigError, match=field):
        TrainConfig.from_dict({field: value}, "x")


def test_nan_in_a_file_and_in_the_constructor_is_refused(tmp_path):
    options = tmp_path / "train.json"
    options.write_text('{"distill_alpha": NaN}')                       # Python's json reads NaN
    with pytest.raises(ConfigError, match=r"train\.json: distill_alpha NaN: expected a finite number in \[0, 1\]"):
        TrainConfig.load(options)
    with pytest.raises(ConfigError, match="iters 0: expected an integer >= 1"):
        TrainConfig(iters=0)
    with pytest.raises(ConfigError, match="use_iqa"):
        NavigatorConfig(use_iqa="false")
    with pytest.raises(ConfigError, match="unknown field"):
        check_dict(TrainConfig, {"lr_decay": 2}, TRAIN_RULES, "x")


# --- numeric flags ----------------------------------------------------------------------------------------------

TRAIN = ["train", "--out", "RUN"]
DISTILL = ["distill", "--out", "RUN", "--teacher", "TEACHER"]


@pytest.mark.parametrize("argv,flag", [
    (TRAIN + ["--iters", "0"], "--iters"), (TRAIN + ["--iters", "-5"], "--iters"),
    (TRAIN + ["--iters", "two"], "--iters"), (TRAIN + ["--time-budget", "-1"], "--time-budget"),
    (TRAIN + ["--time-budget", "inf"], "--time-budget"), (TRAIN + ["--val-max-episodes", "0"], "--val-max-episodes"),
    (TRAIN + ["--batch-size", "0"], "--batch-size"), (TRAIN + ["--batch-size", "-1"], "--batch-size"),
    (TRAIN + ["--lr", "nan"], "--lr"), (TRAIN + ["--lr", "-1"], "--lr"), (TRAIN + ["--val-every", "-1"], "--val-every"),
    (TRAIN + ["--seed", "-1"], "--seed"), (["pretrain", "--out", "RUN", "--iters", "0"], "--iters"),
    (DISTILL + ["--alpha", "nan"], "--alpha"), (DISTILL + ["--alpha", "5"], "--alpha"),
    (DISTILL + ["--pretrain-iters", "-1"], "--pretrain-iters"),
    (["evaluate", "--preds", "P", "--resamples", "0"], "--resamples"),
    (["predict", "--run", "RUN", "--out", "P", "--sample", "0"], "--sample"),
    (["predict", "--run", "RUN", "--out", "P", "--checkpoint", "nope"], "--checkpoint"),
    (["export", "onnx", "--run", "RUN", "--out", "O", "--checkpoint", "nope"], "--checkpoint"),
    (["export", "onnx", "--run", "RUN", "--out", "O", "--opset", "15"], "--opset"),
    (["demo", "--iters", "0"], "--iters"), (["demo", "--distill-iters", "-1"], "--distill-iters"),
    (["bench", "efficiency", "--threads", "0"], "--threads"), (["bench", "efficiency", "--warmup", "-1"], "--warmup"),
    (["bench", "efficiency", "--repeats", "0"], "--repeats"), (["bench", "env", "--batch-size", "0"], "--batch-size"),
    (["features", "build", "--dim", "0"], "--dim"), (["world", "build", "--out", "W", "--seed", "-1"], "--seed"),
    (["reproduce", "--seeds", "0", "-2"], "--seeds"),
])
def test_a_bad_number_is_argparses_one_line_error(argv, flag, tmp_path, capsys):
    argv = [str(tmp_path / a) if a.isupper() else a for a in argv]
    line = refused(argv, capsys)
    assert f"argument {flag}" in line
    assert not any(tmp_path.iterdir())


# --- conflicting flags ------------------------------------------------------------------------------------------

def subparser(name: str):
    from qad.cli import build_parser

    return build_parser()._subparsers._group_actions[0].choices[name]


def test_resume_refuses_every_flag_that_would_change_the_run(tiny_root, tmp_path, capsys):
    from qad.commands.train import check_resume_flags
    from qad.train.plan import RunPlan

    run = tmp_path / "run"
    line = refused(["train", "--out", str(run), "--resume", "--device", "cpu"], capsys)
    assert "no train_config.json" in line and not run.exists()              # refused before the folder is made
    run.mkdir()
    TrainConfig(iters=5, batch_size=2, lr=1e-3).save(run / "train_config.json")
    (run / "run.json").write_text(json.dumps({"config": "teacher-small", "data_root": str(tiny_root.resolve())}))
    before = snapshot(tmp_path)
    line = refused(["train", "--out", str(run), "--resume", "--iters", "7", "--lr", "0.1", "--config", "student",
                    "--batch-size", "2", "--data-root", str(tiny_root), "--blind", "--train-config", "cpu",
                    "--device", "cpu", "--no-progress"], capsys)
    assert "--resume" in line and all(f in line for f in ("--iters", "--lr", "--config", "--blind", "--train-config"))
    assert "--batch-size" not in line and "--data-root" not in line        # the values the run has: no change
    assert "--device," not in line and "--no-progress," not in line
    line = refused(["pretrain", "--out", str(run), "--resume", "--seed", "3"], capsys)
    assert "--seed" in line
    TrainConfig(iters=5, batch_size=2, lr=1e-3, seed=5).save(run / "train_config.json")
    line = refused(["train", "--out", str(run), "--resume", "--seed", "0", "--batch-size", "2"], capsys)
    assert "--seed" in line and "--batch-size" not in line    # typed at its default, but not the run's value
    TrainConfig(iters=5, batch_size=2, lr=1e-3).save(run / "train_config.json")
    line = refused(["distill", "--out", str(run), "--teacher", str(tmp_path / "t"), "--resume", "--alpha", "0.3",
                    "--student-config", "student"], capsys)
    assert "--alpha" in line and "--student-config" in line and "--teacher" not in line
    assert snapshot(tmp_path) == before
    parser = subparser("train")                       # --device, --no-progress and the saved values pass the check
    args = parser.parse_args(["--out", str(run), "--resume", "--device", "cuda", "--no-progress", "--iters", "5",
                              "--batch-size", "2", "--config", "teacher-small"])
    check_resume_flags(args, parser, RunPlan.from_run(run))


def test_init_with_a_different_config_and_distill_config_are_refused(tmp_path, capsys):
    from qad.train.plan import init_config_differences

    run, teacher = tmp_path / "run", tmp_path / "teacher"
    (teacher / "best").mkdir(parents=True)
    (teacher / "best" / "model.safetensors").write_bytes(b"")
    (teacher / "best" / "config.json").write_text(get_config("teacher-small", img_feat_dim=40).to_json())
    line = refused(["train", "--out", str(run), "--init", str(teacher), "--config", "student"], capsys)
    assert "--init" in line and "--config student" in line and "text_layers" in line
    line = refused(["pretrain", "--out", str(run), "--init", str(teacher), "--config", "teacher"], capsys)
    assert "hidden_size" in line
    # the config that run has (its feature width comes from the data) is no conflict
    assert init_config_differences(str(teacher), get_config("teacher-small")) == []
    line = refused(["distill", "--out", str(run), "--teacher", str(tmp_path / "t"), "--config", "student"], capsys)
    assert "--student-config" in line and "--config" in line
    line = refused(["distill", "--out", str(run), "--teacher", str(tmp_path / "t"), "--init", str(tmp_path)], capsys)
    assert "--init" in line
    assert not run.exists()


def test_a_named_checkpoint_must_exist(tiny_root, tmp_path, capsys):
    from qad.train.runs import checkpoint_dir

    run = tmp_path / "run"
    (run / "last").mkdir(parents=True)
    (run / "last" / "model.safetensors").write_bytes(b"")
    assert checkpoint_dir(run) == run / "last" == checkpoint_dir(run, "last")   # unnamed: best/, else last/
    with pytest.raises(ConfigError, match=r"no best/ checkpoint.*it has last/"):
        checkpoint_dir(run, "best")
    before = snapshot(tmp_path)
    line = refused(["export", "onnx", "--run", str(run), "--checkpoint", "best", "--out", str(tmp_path / "o")], capsys)
    assert "best/" in line and "last/" in line
    line = refused(["predict", "--run", str(run), "--data-root", str(tiny_root), "--checkpoint", "best",
                    "--out", str(tmp_path / "p.json")], capsys)
    assert "best/" in line and "last/" in line
    assert snapshot(tmp_path) == before


# --- qad world build --out -------------------------------------------------------------------------------------

@pytest.mark.parametrize("manifest", [None, '{"format": "my notes"}', "not json"])
def test_world_build_leaves_a_folder_that_is_not_a_world_alone(tmp_path, capsys, manifest):
    out = tmp_path / "mine"
    (out / "sub").mkdir(parents=True)
    (out / "notes.txt").write_text("keep me")
    (out / "sub" / "data.bin").write_bytes(b"\x00\x01")
    if manifest is not None:
        (out / "WORLD.json").write_text(manifest)
    before = snapshot(tmp_path)
    line = refused(["world", "build", "--out", str(out), "--no-features"], capsys)
    assert str(out) in line and "not a built world" in line
    assert snapshot(tmp_path) == before


def test_world_build_refuses_a_file_and_accepts_a_previous_world(tmp_path, capsys):
    from qad.data.world.build import MANIFEST, check_out_dir

    target = tmp_path / "file"
    target.write_text("x")
    line = refused(["world", "build", "--out", str(target), "--no-features"], capsys)
    assert "not a folder" in line and target.read_text() == "x"
    world = tmp_path / "world"
    world.mkdir()
    check_out_dir(world)                                                      # empty: fine
    (world / MANIFEST).write_text(json.dumps({"format": "qad built-in world", "version": 1}))
    (world / "R2R").mkdir()
    check_out_dir(world)                                                      # a previous build: replaced
    check_out_dir(tmp_path / "new")                                           # absent: fine
    help_text = main_help(["world", "build"], capsys)
    assert "WORLD.json" in help_text and "replaced" in help_text


# --- qad models, and the help that points to it ------------------------------------------------------------------

def main_help(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


def test_train_help_points_to_commands_that_exist(capsys):
    from qad.cli import build_parser

    commands = set(build_parser()._subparsers._group_actions[0].choices)
    for argv in (["train"], ["distill"], ["pretrain"]):
        named = set(re.findall(r"`qad ([a-z]+)", main_help(argv, capsys)))
        assert named <= commands, named - commands
    assert "qad models" in main_help(["train"], capsys) and "models" in commands


def test_qad_models_lists_every_preset_with_its_size_and_the_recipes(capsys):
    assert main(["models", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    rows = {row["preset"]: row for row in listing["presets"]}
    assert list(rows) == list(PRESETS) and set(listing["train_presets"]) == set(TRAIN_PRESETS)
    assert rows["teacher"]["params"] > rows["student"]["params"] > rows["student-small"]["params"] > 0
    assert rows["teacher-small"]["hidden_size"] == 384 and rows["teacher"]["depths"] == "6/2/4/3"
    assert main(["models"]) == 0
    text = capsys.readouterr().out
    assert all(name in text for name in [*PRESETS, *TRAIN_PRESETS])
