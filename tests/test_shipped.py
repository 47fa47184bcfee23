"""The demo's shipped weights (qad.shipped): packed from finished runs with the frozen text backbone left out,
checked by sha256 before use, refused when changed, damaged, too large or of another world; and the set in the
repository is what the demo's from-scratch recipe trains."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from qad import shipped
from qad.errors import ConfigError, DataError
from qad.models import Navigator, NavigatorConfig, get_config
from test_train import TINY_MODEL

FROZEN = {**TINY_MODEL, "text_init": True, "text_frozen": True}


def _config(path, **changes):
    path.write_text(get_config("student", **{**FROZEN, **changes}).to_json())
    return str(path)


@pytest.fixture
def runs(tiny_root, tmp_path, monkeypatch):
    """A teacher, its distilled student and the student alone, each 2 iterations on the tiny root."""
    from qad.cli import main

    runs = tmp_path / "runs"
    teacher = _config(tmp_path / "teacher.json", text_layers=1)
    student = _config(tmp_path / "student.json", text_layers=0, hidden_size=16)
    common = [
        "--data-root",
        str(tiny_root),
        "--iters",
        "2",
        "--batch-size",
        "2",
        "--val-every",
        "2",
        "--val-max-episodes",
        "2",
        "--no-progress",
    ]
    assert main(["train", *common, "--config", teacher, "--out", str(runs / "teacher")]) == 0
    assert (
        main(
            [
                "distill",
                *common,
                "--teacher",
                str(runs / "teacher"),
                "--student-config",
                student,
                "--pretrain-iters",
                "1",
                "--out",
                str(runs / "student"),
            ]
        )
        == 0
    )
    assert main(["train", *common, "--config", student, "--out", str(runs / "student-alone")]) == 0
    monkeypatch.setattr(shipped, "world_name", lambda: tiny_root.name)
    monkeypatch.setattr(shipped, "is_demo_world", lambda root: Path(root).name == tiny_root.name)
    return runs


def test_pack_leaves_the_frozen_backbone_out_and_loads_back_the_same_models(runs, tmp_path):
    from safetensors import safe_open

    from qad.train.runs import load_run_model

    dest = tmp_path / "weights"
    manifest = shipped.pack(runs, dest)
    assert shipped.check(dest) == json.loads((dest / shipped.MANIFEST).read_text()) == manifest
    assert set(manifest["models"]) == set(shipped.MODELS)
    assert manifest["bytes"] == sum((dest / f).stat().st_size for f in manifest["files"])
    for name in shipped.MODELS:
        with safe_open(str(dest / name / "model.safetensors"), framework="pt") as f:
            assert f.keys() and not [k for k in f.keys() if k.startswith("text.bert.")]
        packed, trained = Navigator.from_pretrained(dest / name).state_dict(), load_run_model(runs / name).state_dict()
        assert packed.keys() == trained.keys() and all(torch.equal(packed[k], trained[k]) for k in packed), name
    recorded = [json.loads((runs / "student" / stage / "run.json").read_text()) for stage in ("pretrain", "finetune")]
    assert [stage["command"] for stage in manifest["models"]["student"]["stages"]] == [r["command"] for r in recorded]
    assert [stage["started"] for stage in manifest["models"]["student"]["stages"]] == [r["started"] for r in recorded]
    assert manifest["models"]["student"]["iterations"] == 1 + 2
    assert (dest / "student" / "query_projection.safetensors").is_file()  # the student is narrower: NTD projects


def test_a_teacher_continued_from_another_run_ships_its_whole_lineage(runs, tiny_root, tmp_path):
    """A teacher trained on with ``--init`` from the first one: the manifest names both runs as stages (each the
    iterations it added), and the shipped log is the whole curve, the first run's up to the checkpoint taken."""
    from qad.cli import main
    from qad.train.curves import learning_curve

    first = runs / "teacher"
    (first / "log.jsonl").write_text((first / "log.jsonl").read_text() + json.dumps({"iter": 3, "loss": 1.0}) + "\n")
    moved = tmp_path / "first-teacher"
    shutil.move(str(first), moved)                                     # the continued run takes its place
    assert main(["train", "--init", str(moved), "--data-root", str(tiny_root), "--iters", "2", "--batch-size", "2",
                 "--val-every", "2", "--val-max-episodes", "2", "--no-progress", "--out", str(first)]) == 0
    manifest = shipped.pack(runs, tmp_path / "weights")
    stages = manifest["models"]["teacher"]["stages"]
    commands = [json.loads((run / "run.json").read_text())["command"] for run in (moved, first)]
    assert [stage["command"] for stage in stages] == commands and [s["iterations"] for s in stages] == [2, 2]
    assert manifest["models"]["teacher"]["iterations"] == 4    # the first run's record after its best/ left out
    shipped_curve = learning_curve(tmp_path / "weights" / "teacher")
    assert [(p.iter, p.seconds, p.values) for p in shipped_curve] == [
        (p.iter, p.seconds, p.values) for p in learning_curve(first)] and [p.iter for p in shipped_curve] == [2, 4]


def test_a_run_started_from_a_relative_init_keeps_its_lineage_read_from_elsewhere(runs, tiny_root, tmp_path,
                                                                                   monkeypatch, capsys):
    """run.json records ``--init`` absolute: before, ``--init teacher`` was recorded as given, and ``qad viz
    learning`` run from another folder lost the source's curve (a note, its own iterations only)."""
    from qad.cli import main
    from qad.train.curves import lineage

    monkeypatch.chdir(runs)
    assert main(["train", "--init", "teacher", "--data-root", str(tiny_root), "--iters", "2", "--batch-size", "2",
                 "--val-every", "2", "--val-max-episodes", "2", "--no-progress", "--out", "more"]) == 0
    assert json.loads((runs / "more" / "run.json").read_text())["init"] == str(runs / "teacher")
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    logs = [log for log, _ in lineage(runs / "more")]
    assert logs == [runs / "teacher" / "log.jsonl", runs / "more" / "log.jsonl"]
    assert "note" not in capsys.readouterr().err


def test_check_refuses_a_changed_a_missing_file_and_another_world(runs, tmp_path, monkeypatch):
    dest = tmp_path / "weights"
    shipped.pack(runs, dest)
    bad = tmp_path / "changed"
    shutil.copytree(dest, bad)
    weights = bad / "teacher" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"teacher/model.safetensors: sha256 \w+ differs"):
        shipped.check(bad)
    gone = tmp_path / "gone"
    shutil.copytree(dest, gone)
    (gone / "student" / "log.jsonl").unlink()
    with pytest.raises(DataError, match="missing"):
        shipped.check(gone)
    monkeypatch.setattr(shipped, "world_name", lambda: "small-seed0-v999")
    with pytest.raises(DataError, match="trained on world .* this qad builds small-seed0-v999"):
        shipped.check(dest)


def test_pack_over_the_size_limit_leaves_the_old_set(runs, tmp_path, monkeypatch):
    dest = tmp_path / "weights"
    shipped.pack(runs, dest)
    before = {p: p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    monkeypatch.setattr(shipped, "MAX_BYTES", 1000)
    with pytest.raises(ConfigError, match="more than"):
        shipped.pack(runs, dest)
    assert {p: p.read_bytes() for p in dest.rglob("*") if p.is_file()} == before
    assert not dest.with_name("weights.tmp").exists()


def test_share_text_only_for_the_untouched_packaged_backbone(tmp_path):
    from safetensors.torch import load_file, save_file

    trained = Navigator(get_config("student", **{**TINY_MODEL, "text_init": True}))
    with pytest.raises(ConfigError, match="only a frozen pretrained"):
        trained.save_pretrained(tmp_path / "a", share_text=True)
    frozen = Navigator(get_config("student", **FROZEN))
    assert not any(p.requires_grad for p in frozen.text.bert.parameters())
    frozen.train()
    assert not frozen.text.bert.training and frozen.pano.training  # no dropout in the frozen backbone
    with torch.no_grad():
        frozen.text.bert.embeddings.word_embeddings.weight[5] += 1.0
    with pytest.raises(ConfigError, match="is not the encoder's"):
        frozen.save_pretrained(tmp_path / "b", share_text=True)
    with torch.no_grad():
        frozen.text.bert.embeddings.word_embeddings.weight[5] -= 1.0
    frozen.save_pretrained(tmp_path / "c", share_text=True)
    weights = tmp_path / "c" / "model.safetensors"
    save_file(load_file(str(weights)), str(weights), metadata={"format": "pt", "text_backbone": "0" * 64})
    with pytest.raises(DataError, match="that encoder here differs"):
        Navigator.from_pretrained(tmp_path / "c")


def test_the_shipped_set_is_the_from_scratch_recipe():
    from qad import demo

    manifest = shipped.check()
    assert manifest["bytes"] <= shipped.MAX_BYTES == 25_000_000
    assert sum(p.stat().st_size for p in shipped.SHIPPED.rglob("*") if p.is_file()) <= shipped.MAX_BYTES
    models = manifest["models"]
    assert models["teacher"]["preset"] == "demo-teacher" and models["teacher"]["iterations"] == demo.TEACHER_ITERS
    assert [s["iterations"] for s in models["student"]["stages"]] == [demo.DISTILL_PRETRAIN_ITERS, demo.DISTILL_ITERS]
    assert models["student-alone"]["iterations"] == demo.UNDISTILLED_ITERS
    cadence = {"teacher": "teacher", "student": "student", "student-alone": "undistilled"}
    for name, stage in cadence.items():   # what --from-scratch validates on, and how often
        command = models[name]["stages"][-1]["command"]
        assert f"--val-every {demo.VAL_EVERY[stage]} " in command
        assert f"--val-max-episodes {demo.VAL_EPISODES} " in command
    for name in shipped.MODELS:
        config = json.loads((shipped.SHIPPED / name / "config.json").read_text())
        preset = "demo-teacher" if name == "teacher" else "demo-student"
        # fields added since (defaulting to what the shipped models were built with) may be absent from the file
        assert set(config) <= set(get_config(preset).to_dict()), name
        assert NavigatorConfig.from_dict(config) == get_config(preset), name
        for stage in models[name]["stages"]:
            assert "--batch-size 16" in stage["command"] and "--seed 0" in stage["command"]


def test_a_shared_checkpoint_that_still_holds_backbone_tensors_is_refused(tmp_path):
    from safetensors.torch import load_file, save_file

    frozen = Navigator(get_config("student", **FROZEN))
    frozen.save_pretrained(tmp_path / "c", share_text=True)
    weights = tmp_path / "c" / "model.safetensors"
    tensors = load_file(str(weights))
    from safetensors import safe_open

    with safe_open(str(weights), framework="pt") as f:
        digest = f.metadata()["text_backbone"]
    extra = {"text.bert.embeddings.LayerNorm.bias": torch.zeros(384)}
    save_file({**tensors, **extra}, str(weights), metadata={"format": "pt", "text_backbone": digest})
    with pytest.raises(DataError, match="leaves the text backbone out, yet holds text.bert"):
        Navigator.from_pretrained(tmp_path / "c")
