"""Issue 34, fifth pass: outputs checked before any work (reproduce, bench additions, slots, train, rollout, demo,
export), a paired comparison of a file with itself, and what the fresh hostile round found. Each test asserts what
survives on disk and the one line printed (docs/reliability.md lists each promise with its test)."""

from __future__ import annotations

import json
import os
import stat
import threading
from pathlib import Path

import numpy as np
import pytest

from qad.cli import main
from test_reliability3 import _one_line, _snapshot


def _must_not_run(*args, **kwargs):
    raise AssertionError("the work started before --out was checked")


def _user_folder(tmp_path: Path) -> Path:
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "tables.md").write_text("# my tables")
    (mine / "notes.txt").write_text("mine")
    return mine


def _preds(tmp_path: Path) -> Path:
    """Predictions that stop at the start of every val_unseen episode of the tiny root."""
    path = tmp_path / "p.json"
    starts = {5: "b0", 6: "b1", 7: "b0"}
    path.write_text(json.dumps([{"instr_id": f"{p}_{k}", "trajectory": [[vp, 0.0, 0.0]]}
                                for p, vp in starts.items() for k in range(3)]))
    return path


# ------------------------------------------------------------------ 1. --out checked before any work
@pytest.mark.parametrize("case", ["a file", "under a file", "a folder of the user's", "in the data root"])
@pytest.mark.parametrize("command", ["reproduce", "additions"])
def test_reproduce_and_additions_check_out_before_any_work(tiny_root, tmp_path, capsys, monkeypatch, case,
                                                           command):
    """Before, `qad reproduce --out FILE` built the world (or loaded the root) and failed on `FILE/configs`; a folder
    of the user's got the runs and tables.md written into it."""
    import qad.additions
    import qad.pipeline

    monkeypatch.setattr(qad.pipeline, "run_reproduce", _must_not_run)
    monkeypatch.setattr(qad.additions, "run_additions", _must_not_run)
    afile = tmp_path / "afile"
    afile.write_text("keep")
    out, needle = {
        "a file": (afile, "is a file, not a directory"),
        "under a file": (afile / "x", "is a file, not a directory"),
        "a folder of the user's": (_user_folder(tmp_path), "not empty and not a qad"),
        "in the data root": (tiny_root / "runs", "an input of this command"),
    }[case]
    before = _snapshot(tmp_path)
    argv = (["reproduce", "--budget", "tiny"] if command == "reproduce" else ["bench", "additions", "--iters", "1"])
    root = [] if case == "a file" else ["--data-root", str(tiny_root)]  # without it, the world would be built
    assert main([*argv, *root, "--out", str(out)]) == 2
    _one_line(capsys, f"--out {out}", needle)
    assert _snapshot(tmp_path) == before and not (tmp_path / "qad_cache" / "world").exists()


@pytest.mark.parametrize("command", ["reproduce", "additions"])
def test_reproduce_and_additions_go_on_in_their_own_folder(tiny_root, tmp_path, monkeypatch, command):
    """A stopped or finished reproduction (configs/, seed0/, tables.md) or additions run is continued, not refused."""
    import qad.additions
    import qad.pipeline

    called = []
    monkeypatch.setattr(qad.pipeline, "run_reproduce", lambda *a, **k: called.append(a))
    monkeypatch.setattr(qad.additions, "run_additions", lambda *a, **k: called.append(a) or {"header": "",
                                                                                             "markdown": ""})
    out = tmp_path / "out"
    entries = ["configs", "seed0", "tables.md"] if command == "reproduce" else ["configs", "preds", "paper",
                                                                                "additions.json"]
    for name in entries:
        (out / name).mkdir(parents=True) if "." not in name else (out / name).write_text("{}")
    argv = ["reproduce", "--budget", "tiny"] if command == "reproduce" else ["bench", "additions", "--iters", "1"]
    assert main([*argv, "--data-root", str(tiny_root), "--out", str(out)]) == 0 and len(called) == 1


@pytest.mark.parametrize("command", ["bench slots", "bench train", "bench rollout", "demo", "export onnx",
                                     "world build", "features build"])
def test_every_output_is_checked_before_the_work(tiny_root, tmp_path, capsys, monkeypatch, command):
    """Before, bench slots and bench train ran their rollouts or steps and then failed on --out; export named its
    temporary folder (`.x.tmpPID: Not a directory`); the demo checked the shipped weights first; world and features
    build said only `File exists` or `Not a directory`."""
    import qad.data.feature_builder
    import qad.data.world
    import qad.demo
    import qad.train.bench
    import qad.train.runs

    for module, name in ((qad.train.runs, "slot_report"), (qad.train.runs, "load_run_model"),
                         (qad.train.runs, "run_model_and_data"), (qad.train.bench, "bench_train"),
                         (qad.demo, "run"), (qad.data.world, "build_world"),
                         (qad.data.feature_builder, "build_features")):
        monkeypatch.setattr(module, name, _must_not_run)
    run = tmp_path / "run"
    (run / "best").mkdir(parents=True)
    (run / "best" / "model.safetensors").write_bytes(b"")
    afile = tmp_path / "afile"
    afile.write_text("keep")
    out = afile / "x.json"
    argv = {
        "bench slots": ["bench", "slots", "--run", str(run)],
        "bench train": ["bench", "train", "--presets", "student-small", "--data-root", str(tiny_root)],
        "bench rollout": ["bench", "rollout", "--runs", str(run), "--data-root", str(tiny_root)],
        "demo": ["demo"],
        "export onnx": ["export", "onnx", "--run", str(run)],
        "world build": ["world", "build"],
        "features build": ["features", "build", "--data-root", str(tiny_root)],
    }[command]
    assert main([*argv, "--out", str(out)]) == 2
    _one_line(capsys, f"--out {out}", "is a file, not a directory")
    assert afile.read_text() == "keep"


# ------------------------------------------------------------------ 2. a comparison of a file with itself
@pytest.mark.parametrize("how", ["the same path", "a link", "a path through .."])
def test_evaluate_against_the_same_file_is_refused(tiny_root, tmp_path, capsys, how):
    preds = _preds(tmp_path)
    (tmp_path / "sub").mkdir()
    os.symlink(preds, tmp_path / "link.json")
    other = {"the same path": preds, "a link": tmp_path / "link.json",
             "a path through ..": tmp_path / "sub" / ".." / "p.json"}[how]
    before = _snapshot(tmp_path)
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--against", str(other),
                 "--out", str(tmp_path / "scores.json")]) == 2
    _one_line(capsys, f"--against {other}", f"the --preds file {preds} itself")
    assert _snapshot(tmp_path) == before


def test_evaluate_against_a_copy_warns_that_every_difference_is_zero(tiny_root, tmp_path, capsys):
    preds = _preds(tmp_path)
    copy = tmp_path / "copy.json"
    copy.write_text(json.dumps(json.loads(preds.read_text()), indent=2))  # the same predictions, written otherwise
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--against", str(copy)]) == 0
    err = capsys.readouterr().err
    assert f"--against {copy} holds the same predictions as --preds {preds}: every paired difference is 0" in err


def test_a_bootstrap_of_a_million_resamples_is_drawn_in_blocks(tiny_root, tmp_path, capsys, monkeypatch):
    """Before, `--resamples 1000000000` allocated resamples x paths indices at once (24 GB on 3 paths); now more than
    a million is refused by the flag and the draws are made in blocks (the default ones unchanged: one block)."""
    from qad.eval import compare

    preds = _preds(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--resamples", "1000000001"])
    assert exit_.value.code == 2
    _one_line(capsys, "--resamples", "1000000001: expected an integer in [1, 1000000]")
    rng = np.random.default_rng(0)
    a = [{"instr_id": str(i), "sr": float(rng.random() < 0.5), "ne": float(rng.random())} for i in range(40)]
    b = [{"instr_id": str(i), "sr": float(rng.random() < 0.4), "ne": float(rng.random())} for i in range(40)]
    whole = compare.paired_comparison(a, b, resamples=500)
    monkeypatch.setattr(compare, "DRAWS_AT_ONCE", 1 << 30)
    assert compare.paired_comparison(a, b, resamples=500) == whole  # one block either way: the same numbers
    monkeypatch.setattr(compare, "DRAWS_AT_ONCE", 40 * 7)  # 7 resamples per block
    blocks = compare.paired_comparison(a, b, resamples=500)
    assert blocks["resamples"] == 500 and blocks["sr"]["diff"] == whole["sr"]["diff"]
    assert blocks["sr"]["lo"] <= blocks["sr"]["diff"] <= blocks["sr"]["hi"]


# ------------------------------------------------------------------ 3. the hostile round's finds
def _replace_in(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


BIG = "1" + "0" * 400  # a JSON integer beyond any float
HUGE = "1" + "0" * 5000  # beyond Python's 4300-digit limit for reading an integer


@pytest.mark.parametrize("where", ["annotation distance", "annotation heading", "connectivity pose",
                                   "prediction heading", "train config lr"])
@pytest.mark.parametrize("number", [BIG, HUGE], ids=["400 digits", "5000 digits"])
def test_integers_beyond_a_float_are_one_line_naming_file_and_record(tiny_root, tmp_path, capsys, where, number):
    """Before: `OverflowError: int too large to convert to float`, or `ValueError: Exceeds the limit (4300 digits)`,
    as tracebacks. Now they read as infinities, which each reader's finiteness check names."""
    preds = _preds(tmp_path)
    ann, conn = tiny_root / "R2R" / "R2R_val_unseen.json", tiny_root / "connectivity" / "scanB_connectivity.json"
    argv = ["evaluate", "--data-root", str(tiny_root), "--preds", str(preds)]
    file, record = {
        "annotation distance": (ann, "[path_id 5]"), "annotation heading": (ann, "[path_id 5]"),
        "connectivity pose": (conn, "[b0]"), "prediction heading": (preds, "[5_0]"),
        "train config lr": (tmp_path / "tc.json", "lr"),
    }[where]
    if where == "annotation distance":
        _replace_in(ann, '"distance": 3.0', f'"distance": {number}')
    elif where == "annotation heading":
        _replace_in(ann, '"heading": 0.0', f'"heading": {number}')
    elif where == "connectivity pose":
        _replace_in(conn, '"pose": [1, 0, 0, 0,', f'"pose": [1, 0, 0, {number},')
    elif where == "prediction heading":
        _replace_in(preds, '[["b0", 0.0, 0.0]]', f'[["b0", {number}, 0.0]]')
    else:
        file.write_text('{"lr": %s}' % number)
        argv = ["train", "--data-root", str(tiny_root), "--config", "student-small", "--train-config", str(file),
                "--iters", "1", "--no-progress", "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    line = _one_line(capsys, str(file), record)
    assert "inf" in line.lower() or "finite" in line
    assert not (tmp_path / "run").exists()


def test_an_output_that_is_a_pipe_device_or_link_is_written_to_not_replaced(tiny_root, tmp_path, capsys):
    """Before, `--out /dev/null` (or /dev/stdout, /dev/full, a FIFO) was replaced by a regular file: as root, the
    machine's /dev/null became a JSON file. Now a target that is not a regular file is written to, and a link's
    target is replaced, the link kept (`--out /dev/stdout > file`)."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(fifo)]) == 0
    reader.join(timeout=30)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and len(json.loads(got[0])) == 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo", "qad_cache", "tiny_root"]  # no temp file either
    target, link = tmp_path / "target.json", tmp_path / "link.json"
    target.write_text("old")
    link.symlink_to(target)
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(link)]) == 0
    assert link.is_symlink() and len(json.loads(target.read_text())) == 9


@pytest.mark.parametrize("victim", ["run.json", "train_config.json", "best/config.json", "results.json of a demo"])
def test_a_file_output_never_replaces_a_record_of_a_qad_output(tiny_root, tmp_path, capsys, victim):
    """Before, `qad baseline --out RUN/run.json` (a run the command does not read) replaced the run's record."""
    run = tmp_path / "run"
    (run / "best").mkdir(parents=True)
    for name in ("run.json", "train_config.json", "best/config.json", "best/trainer_state.json"):
        (run / name).write_text('{"stage": "train"}')
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "results.json").write_text('{"targets": {}, "made": "today"}')
    target = demo / "results.json" if victim.endswith("demo") else run / victim
    before = _snapshot(tmp_path)
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(target)]) == 2
    needle = "a checkpoint of the qad train output" if "best" in victim else "is a record of the qad"
    _one_line(capsys, f"--out {target}", needle)
    assert _snapshot(tmp_path) == before
    beside = run / "stop.json"  # a new file beside the records is still fine
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(beside)]) == 0


@pytest.mark.parametrize("record, needle", [(5, "[#0]: a viewpoint record must be an object, got int"),
                                            ("no pose", "[b0]: malformed viewpoint record: no field 'pose'")])
def test_a_connectivity_record_of_the_wrong_shape_is_named_plainly(tiny_root, tmp_path, capsys, record, needle):
    """Before: `'int' object is not subscriptable`, and a missing pose as `malformed viewpoint record: 'pose'`."""
    conn = tiny_root / "connectivity" / "scanB_connectivity.json"
    records = json.loads(conn.read_text())
    records[0] = record if record == 5 else {k: v for k, v in records[0].items() if k != "pose"}
    conn.write_text(json.dumps(records))
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(_preds(tmp_path))]) == 2
    _one_line(capsys, str(conn), needle)


def test_an_empty_instruction_is_refused(tiny_root, tmp_path, capsys):
    """An instruction of no words gave an episode to train on or score without a word said."""
    ann = tiny_root / "R2R" / "R2R_train.json"
    records = json.loads(ann.read_text())
    records[1]["instructions"][2] = "   "
    ann.write_text(json.dumps(records))
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--split", "train",
                 "--out", str(tmp_path / "b.json")]) == 2
    _one_line(capsys, str(ann), "[path_id 2]", "instruction 2 is empty")
    assert not (tmp_path / "b.json").exists()
