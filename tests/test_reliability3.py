"""Issue 34's cases (reliability, third pass): each asserts what survives on disk and the one line printed."""

from __future__ import annotations

import errno
import json
import os
import re
import struct
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import conftest
from qad.cli import main
from qad.models import get_config

TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=4, text_init=False)


def _one_line(capsys, *needles: str) -> str:
    """The one error line on stderr (progress bars and notes aside), holding every needle; no traceback."""
    text = capsys.readouterr().err
    err = [line for line in text.splitlines() if line.startswith("qad: error")]
    assert len(err) == 1 and "Traceback" not in text, text[-3000:]
    assert all(n in err[0] for n in needles), err
    return err[0]


def _train_args(root: Path, tmp: Path, out: Path, *more) -> list[str]:
    cfg = tmp / "tiny.json"
    if not cfg.exists():
        cfg.write_text(get_config("student", **TINY, dropout=0.0, feat_dropout=0.0).to_json())
    return ["train", "--data-root", str(root), "--config", str(cfg), "--iters", "2", "--batch-size", "3",
            "--val-every", "2", "--alg", "imitation", "--no-progress", "--out", str(out), *more]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny finished train run on the tiny root (shared by the tests that only read it)."""
    base = tmp_path_factory.mktemp("trained")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("QAD_CACHE", str(base / "cache"))
        root = conftest.tiny_root.__wrapped__(base)
        run = base / "teacher"
        assert main(_train_args(root, base, run)) == 0
    return root, run


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------------------ data loss
def test_demo_never_writes_into_a_folder_of_the_users(tmp_path, capsys):
    mine = tmp_path / "mine"
    (mine / "preds").mkdir(parents=True)
    (mine / "results.json").write_text('{"my": "numbers"}')
    (mine / "report.md").write_text("# my report")
    before = _snapshot(mine)
    assert main(["demo", "--out", str(mine), "--no-progress"]) == 2
    _one_line(capsys, str(mine), "not empty and not a qad demo output")
    assert _snapshot(mine) == before and sorted(p.name for p in mine.iterdir()) == ["preds", "report.md",
                                                                                     "results.json"]


def test_distill_into_a_finished_train_run_is_refused(trained, tmp_path, capsys):
    root, run = trained
    before = _snapshot(run)
    assert main(["distill", "--data-root", str(root), "--teacher", str(run), "--iters", "2", "--pretrain-iters", "0",
                 "--no-progress", "--out", str(run)]) == 2
    _one_line(capsys, str(run), "holds a qad train output, not a distill one")
    assert _snapshot(run) == before


def test_distill_again_with_another_teacher_or_iters_is_refused(trained, tmp_path, capsys):
    root, run = trained
    out = tmp_path / "student"
    common = ["distill", "--data-root", str(root), "--pretrain-iters", "0", "--batch-size", "3", "--val-every", "0",
              "--student-config", str(run.parent / "tiny.json"), "--no-progress",
              "--out", str(out)]
    assert main([*common, "--teacher", str(run), "--iters", "1"]) == 0
    stages = json.loads((out / "distill_stages.json").read_text())         # what a --resume plans from
    assert stages["finetune"]["iters"] == 1 and stages["pretrain"] is None
    assert stages["student"] == str(run.parent / "tiny.json")
    capsys.readouterr()
    before = _snapshot(out)
    other = tmp_path / "other-teacher"
    os.symlink(run, other)
    assert main([*common, "--teacher", str(other), "--iters", "1"]) == 2
    _one_line(capsys, "teachers.json differs in finetune")
    assert main([*common, "--teacher", str(run), "--iters", "3"]) == 2
    _one_line(capsys, "train_config.json differs in iters")
    assert _snapshot(out) == before
    assert main([*common, "--teacher", str(run), "--iters", "1"]) == 0   # the same settings: its own output


def test_evaluate_and_baseline_never_write_over_their_inputs(tiny_root, tmp_path, capsys):
    preds = tmp_path / "p.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(preds)]) == 0
    capsys.readouterr()
    kept = preds.read_bytes()
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--out", str(preds)]) == 2
    _one_line(capsys, "is an input of this command")
    assert preds.read_bytes() == kept
    ann = tiny_root / "R2R" / "R2R_val_unseen.json"
    annotations = ann.read_bytes()
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(ann)]) == 2
    _one_line(capsys, str(ann), "an input of this command")
    assert ann.read_bytes() == annotations


# ------------------------------------------------------------------------------------------ records that lie
def test_a_flipped_byte_in_a_run_checkpoint_is_refused(trained, tmp_path, capsys):
    root, run = trained
    copy = tmp_path / "run"
    import shutil

    shutil.copytree(run, copy, symlinks=True)
    weights = (copy / "best").resolve() / "model.safetensors"
    data = bytearray(weights.read_bytes())
    weights.unlink()  # best/ and last/ may share the file (a hard link): change this copy only
    header = struct.unpack("<Q", data[:8])[0]
    data[8 + header + 3] ^= 0x7F  # a weight's exponent byte: still a finite number
    weights.write_bytes(bytes(data))
    out = tmp_path / "p.json"
    assert main(["predict", "--run", str(copy), "--out", str(out)]) == 2
    _one_line(capsys, "model.safetensors", "changed since it was saved")
    assert not out.exists()
    state = json.loads(((copy / "best").resolve() / "trainer_state.json").read_text())
    assert set(state["sha256"]) == {"model.safetensors", "config.json", "optimizer.safetensors"}


def test_a_checkpoint_without_digests_still_loads(trained, tmp_path):
    from qad.models import Navigator

    root, run = trained
    import shutil

    folder = tmp_path / "old"
    shutil.copytree((run / "best").resolve(), folder)
    state = json.loads((folder / "trainer_state.json").read_text())
    del state["sha256"]
    (folder / "trainer_state.json").write_text(json.dumps(state))
    assert Navigator.from_pretrained(folder) is not None


@pytest.mark.parametrize("case", ["1e38", "int8", "group", "strings"])
def test_features_the_model_cannot_use_are_refused(trained, tmp_path, capsys, case):
    root, run = trained
    width = json.loads(((run / "best").resolve() / "config.json").read_text())["img_feat_dim"]
    path = tmp_path / "views.h5"
    with h5py.File(path, "w") as h5:
        from qad.data.graph import GraphStore

        graphs = GraphStore(root)
        for scan in graphs.scans():
            for vp in graphs[scan].viewpoints:
                key = f"{scan}_{vp}"
                if case == "1e38":
                    h5.create_dataset(key, data=np.full((36, width), 1e38, np.float32))
                elif case == "int8":
                    h5.create_dataset(key, data=np.ones((36, width), np.int8))
                elif case == "group":
                    h5.create_group(key)
                else:
                    h5.create_dataset(key, data=np.array([b"x"] * 36))
    out = tmp_path / "p.json"
    assert main(["predict", "--run", str(run), "--data-root", str(root), "--view-features", str(path),
                 "--out", str(out)]) == 2
    line = _one_line(capsys)
    if case == "1e38":
        assert "episode " in line and "not finite" in line
    else:
        assert str(path) in line and {"int8": "int8", "group": "group", "strings": "expected floating-point"}[
            case] in line
    assert not out.exists()


@pytest.mark.parametrize("case", ["string flags", "nan position", "duplicate id"])
def test_connectivity_fields_are_typed(tiny_root, tmp_path, capsys, case):
    conn = tiny_root / "connectivity" / "scanB_connectivity.json"
    records = json.loads(conn.read_text())
    if case == "string flags":
        records[0]["unobstructed"] = ["false" if f is False else f for f in records[0]["unobstructed"]]
        needle = "unobstructed holds 'false'"
    elif case == "nan position":
        records[1]["pose"][3] = float("nan")
        needle = "16 finite numbers"
    else:
        records[2]["image_id"] = records[1]["image_id"]
        needle = "is used again"
    conn.write_text(json.dumps(records))
    out = tmp_path / "p.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(out)]) == 2
    _one_line(capsys, str(conn), needle)
    assert not out.exists()


def test_rxr_language_tags_are_read_whatever_their_case_and_separator(tmp_path, capsys):
    from qad.data.annotations import parse_rxr

    codes = ["en-US", "EN-US", "en_US", "en-IN", "en_in", "EN_IN"] * 4 + ["hi-IN", "te_IN"]
    records = [{"instruction_id": n, "scan": "s", "path": ["a", "b"], "heading": 0.0, "instruction": "go",
                "language": code} for n, code in enumerate(codes)]
    episodes = parse_rxr(records, tmp_path / "rxr.jsonl")
    assert len(episodes) == 24 and {ep.extras["language"] for ep in episodes} == {"en-US", "en-IN"}
    assert "2 of other languages left out (hi-IN 1, te-IN 1)" in capsys.readouterr().err


@pytest.mark.parametrize("splits, needle", [
    (["train", "train"], "names train twice"),
    (["train", "R2R/R2R_train.json"], "twice"),
    (["train", "val_unseen"], "val_unseen (validation split val_unseen)"),
])
def test_training_splits_named_twice_or_validation_splits_are_refused(tiny_root, tmp_path, capsys, splits,
                                                                     needle):
    splits = [str(tiny_root / s) if s.endswith(".json") else s for s in splits]
    out = tmp_path / "run"
    assert main(_train_args(tiny_root, tmp_path, out, "--train-splits", *splits)) == 2
    _one_line(capsys, needle)
    assert not out.exists()


def test_train_on_val_is_recorded_and_a_killed_runs_log_is_replaced(tiny_root, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"stage": "train"}))  # what a run killed before its checkpoint left
    (out / "log.jsonl").write_text(json.dumps({"iter": 1, "loss": 9.0, "killed": True}) + "\n")
    assert main(_train_args(tiny_root, tmp_path, out, "--train-splits", "train", "val_unseen",
                            "--train-on-val")) == 0
    assert "its log is replaced" in capsys.readouterr().err
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert records and not any(r.get("killed") for r in records)
    info = json.loads((out / "run.json").read_text())
    assert info["warnings"] == ["trains on val_unseen (validation split val_unseen): its scores are not held out"]


def test_a_validation_split_that_is_a_path_is_refused(tiny_root, tmp_path, capsys):
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"val_splits": [str(tmp_path / "outside")]}))
    out = tmp_path / "run"
    assert main(_train_args(tiny_root, tmp_path, out, "--train-config", str(recipe))) == 2
    _one_line(capsys, "not a path")
    assert not out.exists() and not list(tmp_path.glob("outside*"))


# ------------------------------------------------------------------------------------------ security
HOSTILE = "p0](javascript:onerror=alert;throw/**/0)"


def test_report_links_only_of_safe_schemes(tmp_path):
    from qad.viz import Section, write_report
    from qad.viz.report import safe_href

    text = (f"- [{HOSTILE}](episodes/p0.html)\n- [x](JaVaScRiPt:alert(1))\n- [y](data:text/html,hi)\n"
            "- [ok](https://example.org/a?b=1&c=2)\n- <script>alert(1)</script>")
    _, page = write_report(tmp_path, "<script>t</script>", [Section("Episodes", text)])
    html = page.read_text()
    hrefs = re.findall(r'href="([^"]*)"', html)
    assert hrefs == ["https://example.org/a?b=1&amp;c=2"], hrefs  # the hostile links stay text
    assert "<script>" not in html and 'href="https://example.org/a?b=1&amp;c=2"' in html
    assert not safe_href(" java\tscript:x") and safe_href("episodes/a.html") and safe_href("#top")


def test_hostile_ids_and_instructions_in_the_browser(tmp_path):
    """The report and the episode viewer with a hostile path_id and instruction, in headless Chromium: no script
    runs (nothing on the console, the page's text unchanged) and no link has a script scheme."""
    from qad.viz import Section, write_report
    from test_viewer import browse

    text = f"- [{HOSTILE}](episodes/p0.html)\n- <script>document.title='pwned'</script><img src=x onerror=alert(1)>"
    _, page = write_report(tmp_path, "<script>document.title='pwned'</script>", [Section("Episodes", text)])
    dom, console = browse(page.as_uri(), "--dump-dom")
    assert console == [], console
    assert "pwned</title>" not in dom and not re.search(r"<script|<img[^>]*onerror", dom)
    assert not [h for h in re.findall(r'href="([^"]*)"', dom) if "script:" in h.lower()]


# ------------------------------------------------------------------------------------------ tracebacks
@pytest.mark.parametrize("case", ["directory", "long name", "under a file"])
def test_an_output_the_os_refuses_is_one_line_and_leaves_no_temp_file(tiny_root, tmp_path, capsys, case):
    preds = tmp_path / "p.json"
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(preds)]) == 0
    capsys.readouterr()
    out = {"directory": tmp_path / "d", "long name": tmp_path / ("x" * 300 + ".json"),
           "under a file": preds / "x.json"}[case]
    if case == "directory":
        out.mkdir()
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--out", str(out)]) == 2
    line = _one_line(capsys, str(out))
    assert case != "long name" or "too long" in line or "longer than this file system allows" in line
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left
    assert preds.is_file() and (case != "directory" or list(out.iterdir()) == [])


def test_a_full_disk_is_exit_1_in_one_line_with_the_old_file_kept(tmp_path, monkeypatch, capsys):
    from qad import paths
    from qad.errors import OutputError

    target = tmp_path / "results.json"
    target.write_text("old")

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(paths.os, "fsync", full)
    with pytest.raises(OutputError) as info:
        paths.atomic_write_text(target, "new")
    assert info.value.exit_code == 1 and "No space left on device" in str(info.value)
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_a_full_disk_during_train_is_exit_1_in_one_line_and_no_half_checkpoint(tiny_root, tmp_path, monkeypatch,
                                                                               capsys):
    from qad.train import checkpoint

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(checkpoint, "_write", full)
    out = tmp_path / "run"
    assert main(_train_args(tiny_root, tmp_path, out)) == 1
    _one_line(capsys, "No space left on device")
    assert not (out / "last").exists() and not (out / "best").exists() and not (out / ".lock").exists()
    assert not [p.name for p in (out / ".ckpt").iterdir()] if (out / ".ckpt").exists() else True


def test_dollar_signs_in_labels_are_drawn_as_text(tmp_path):
    from qad.viz.charts import plot_curves

    log = tmp_path / r"run$\frac$.jsonl"
    log.write_text("\n".join(json.dumps({"iter": i, "loss": 1 / (i + 1)}) for i in range(4)))
    assert plot_curves(log, tmp_path / r"c$\frac$.png").stat().st_size > 0


def test_a_missing_optional_package_is_one_line(monkeypatch, trained, tmp_path, capsys):
    root, run = trained
    monkeypatch.setitem(sys.modules, "onnx", None)
    monkeypatch.setitem(sys.modules, "onnxscript", None)
    out = tmp_path / "export"
    assert main(["export", "onnx", "--run", str(run), "--out", str(out)]) == 2
    _one_line(capsys, "pip install 'qad[export]'")


# ------------------------------------------------------------------------------------------ messages
def test_angles_given_as_strings_are_named(tiny_root, tmp_path, capsys):
    preds = tmp_path / "p.json"
    preds.write_text(json.dumps([{"instr_id": "5_0", "trajectory": [["b0", "4.75", "0"]]}]))
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--only-present"]) == 2
    _one_line(capsys, str(preds), "must be numbers, not strings")
    preds.write_text("[]")
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds)]) == 2
    _one_line(capsys, str(preds), "holds no predictions")


def test_world_stats_refuses_an_unknown_split(tiny_root, capsys):
    assert main(["world", "stats", "--data-root", str(tiny_root), "--split", "nope"]) == 2
    _one_line(capsys, "--split nope", "val_unseen")


def test_reproduce_without_a_budget_prints_its_plan_and_runs_nothing(tmp_path, capsys):
    out = tmp_path / "repro"
    assert main(["reproduce", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert "--budget small" in captured.out and "min on one CPU core" in captured.out
    assert "give --budget" in captured.err and not out.exists()


# ------------------------------------------------------------------------------------------ memory probe
def test_the_memory_probe_does_not_depend_on_the_process_history(tiny_root, tmp_path, monkeypatch):
    """The estimate counts what the probe steps allocate: the same in a warm process, again and again."""
    from qad.models import Navigator
    from qad.train import memory
    from qad.train.config import TrainConfig
    from qad.train.data import load_data
    from qad.train.trainer import Trainer, seed_everything

    monkeypatch.setattr(memory, "PROBE_SIZES", (2, 4))
    data = load_data(tiny_root, "r2r", ["train", "val_unseen"])
    seed_everything(0)
    model = Navigator(get_config("student", **TINY))
    cfg = TrainConfig(iters=1, batch_size=3, lr=1e-3, val_every=0, train_alg="imitation", max_steps=6)
    trainer = Trainer(model, cfg, data, tmp_path / "run", progress=False)
    estimates = set()
    for _ in range(5):
        waste = [np.ones(1 << 20) for _ in range(8)]  # freed pages the next probe may reuse
        del waste
        estimates.add(memory.check_batch_memory(trainer, 64))
    assert len(estimates) == 1 and next(iter(estimates)) > 0


def test_a_text_encoder_holding_only_a_pickled_checkpoint_is_one_line(tiny_root, tmp_path, capsys):
    """A --text-encoder folder with pytorch_model.bin and no model.safetensors: refused, never unpickled."""
    from qad.data.text import resolve_encoder_dir

    packaged = resolve_encoder_dir(None)
    enc = tmp_path / "enc"
    enc.mkdir()
    for name in ("config.json", "vocab.txt", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"):
        if (packaged / name).exists():
            (enc / name).write_bytes((packaged / name).read_bytes())
    (enc / "pytorch_model.bin").write_bytes(b"\x80\x04not really a checkpoint")
    out = tmp_path / "run"
    assert main(["train", "--data-root", str(tiny_root), "--config", "student-small", "--iters", "1",
                 "--text-encoder", str(enc), "--no-progress", "--out", str(out)]) == 2
    _one_line(capsys, "model.safetensors")
    assert not (out / "last").exists() and not (out / "best").exists()


def test_a_pipeline_run_of_other_settings_is_refused_not_reused(trained, tmp_path, capsys):
    """The demo's and reproduce's stages: the same settings reuse a finished run; other iterations are refused."""
    from qad.errors import ConfigError
    from qad.pipeline import stage_config, train_stage

    root, run = trained
    import shutil

    copy = tmp_path / "teacher"
    shutil.copytree(run, copy, symlinks=True)
    saved = json.loads((copy / "train_config.json").read_text())
    cfg = stage_config(saved, iters=saved["iters"])
    before = _snapshot(copy)
    assert train_stage(copy, lambda msg: None, str(run.parent / "tiny.json"), cfg, data_root=str(root)) == copy
    assert _snapshot(copy) == before                                   # reused as it was
    with pytest.raises(ConfigError, match=r"train_config.json differs in iters"):
        train_stage(copy, lambda msg: None, str(run.parent / "tiny.json"), stage_config(saved, iters=7),
                    data_root=str(root))
    assert _snapshot(copy) == before
