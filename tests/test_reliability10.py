"""Reliability, tenth pass: the ninth pass's open items (a viewer loading both models before it refuses an unknown
episode, a resumed distillation that needed its --teacher typed again, a NUL byte in an argument) and the tenth
hostile round's failures, one test per class."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import test_reliability3
from qad.cli import main
from test_reliability3 import _one_line, _snapshot
from test_reliability9 import _checkpoint, distilling  # noqa: F401  (a fixture)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """``test_reliability3``'s tiny finished train run (its folder)."""
    return test_reliability3.trained.__wrapped__(tmp_path_factory)[1]


# ------------------------------------------------------------------ the ninth pass's open items
def test_viz_episode_refuses_an_unknown_episode_before_loading_a_model(tiny_root, tmp_path, capsys, monkeypatch):
    """Before, both models were loaded (8 s on the small world) and then the episode was looked up."""
    import qad.train.runs as runs

    def never(*args, **kwargs):
        raise AssertionError("a model was loaded")

    monkeypatch.setattr(runs, "load_run_model", never)
    out = tmp_path / "e.html"
    argv = ["viz", "episode", "--data-root", str(tiny_root), "--run", str(tmp_path / "nowhere"), "--instr-id",
            "nope_0", "--out", str(out)]
    assert main(argv) == 2
    _one_line(capsys, "R2R_val_unseen.json [nope_0]: no such episode in this split")
    assert not out.exists()


def _stopped_after_pretraining(done: Path, part: Path) -> None:
    shutil.copytree(done, part, symlinks=True)
    for name in ("finetune", "best", ".ckpt", "run.json", "train_config.json"):
        path = part / name
        path.unlink() if path.is_symlink() or path.is_file() else shutil.rmtree(path)


def test_a_resumed_distillation_takes_its_teachers_from_its_record(distilling, tmp_path, capsys):  # noqa: F811
    """Before, ``qad distill --resume --out RUN`` was refused by argparse (--teacher required) though the run
    recorded its teachers in teachers.json; now they are taken from there, and one given that differs is refused
    naming the recorded one."""
    teacher, pre, other = (_checkpoint(tmp_path / n) for n in ("teacher", "pre", "other"))
    done = tmp_path / "done"
    assert main(distilling(done, teacher, "--pretrain-teacher", str(pre))) == 0
    part = tmp_path / "part"
    _stopped_after_pretraining(done, part)
    before = _snapshot(part)
    for flag, value, recorded in (("--teacher", other, teacher), ("--pretrain-teacher", other, pre),
                                  ("--pretrain-teacher", teacher, pre)):
        assert main(["distill", "--resume", "--out", str(part), flag, str(value), "--no-progress"]) == 2
        _one_line(capsys, f"{flag} {value}: is not the teacher this distillation recorded",
                  f"names {recorded.absolute()}", f"drop {flag}")
        assert _snapshot(part) == before
    assert main(["distill", "--resume", "--out", str(part), "--no-progress"]) == 0
    assert (part / "best" / "model.safetensors").is_file()
    record = json.loads((part / "teachers.json").read_text())
    assert record["finetune"] == str(teacher.absolute()) and record["pretrain"] == str(pre.absolute())


def test_a_resume_without_teacher_and_without_a_record_is_refused(distilling, tmp_path, capsys):  # noqa: F811
    teacher = _checkpoint(tmp_path / "teacher")
    done = tmp_path / "done"
    assert main(distilling(done, teacher)) == 0
    part = tmp_path / "part"
    _stopped_after_pretraining(done, part)
    (part / "teachers.json").write_text(json.dumps({"pretrain": str(teacher), "finetune": 3}))
    before = _snapshot(part)
    assert main(["distill", "--resume", "--out", str(part), "--no-progress"]) == 2
    _one_line(capsys, "teachers.json [finetune]: finetune names no teacher checkpoint (a damaged record)")
    (part / "teachers.json").unlink()
    before = _snapshot(part)
    assert main(["distill", "--resume", "--out", str(part), "--no-progress"]) == 2
    _one_line(capsys, f"--resume {part}: no teachers.json there", "name its --teacher")
    assert _snapshot(part) == before
    fresh = tmp_path / "fresh"
    argv = distilling(fresh, teacher)
    i = argv.index("--teacher")
    assert main(argv[:i] + argv[i + 2:]) == 2
    _one_line(capsys, "qad distill needs --teacher RUN_DIR")
    assert not fresh.exists()


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["evaluate", "--preds", "p\x00.json"], "--preds"),
        (["train", "--out", "r\x00un", "--iters", "2"], "--out"),
        (["viz", "episode", "--run", "r", "--instr-id", "1\x00_0", "--out", "e.html"], "--instr-id"),
        (["world", "build", "--size", "small", "--out", "w\x00"], "--out"),
    ],
)
def test_a_nul_byte_in_an_argument_is_one_line(tmp_path, capsys, monkeypatch, argv, flag):
    """Before, ``main([... "a\\x00b" ...])`` from Python ended in os.stat's ValueError traceback ("embedded null
    byte"); no shell can pass one, so the cases come from Python."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as refused:  # argparse's exit
        main(argv)
    assert refused.value.code == 2
    _one_line(capsys, f"argument {flag}: ", "holds a NUL byte")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ the tenth hostile round
def _baseline(root: Path, out: Path, *more: str) -> Path:
    assert main(["baseline", "--agent", "shortest", "--data-root", str(root), "--out", str(out), *more]) == 0
    return out


def test_a_one_way_link_in_a_connectivity_file_is_refused_naming_the_record(tiny_root, tmp_path, capsys):
    """Before, a record listing another as unobstructed while that one did not list it back (a hand edit of one
    side) joined the two anyway: every distance through the new edge changed, scores silently. The release's
    links all go both ways (the 82 scans of /work/shared/data: 38212 links, none one-way)."""
    conn = tiny_root / "connectivity" / "scanA_connectivity.json"
    records = json.loads(conn.read_text())
    records[0]["unobstructed"][3] = True                                # a0 -> a3, a3 does not link back
    conn.write_text(json.dumps(records))
    out = tmp_path / "preds.json"
    argv = ["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--split", "train", "--out", str(out)]
    assert main(argv) == 2
    _one_line(capsys, f"{conn} [a0]: malformed viewpoint record: unobstructed links it to a3, whose record does "
                      "not link back")
    assert not out.exists()
    records[3]["unobstructed"][0] = True                                # both ways: a real edge, read
    conn.write_text(json.dumps(records))
    _baseline(tiny_root, out, "--split", "train")


def test_a_key_given_twice_in_a_json_object_is_refused(tiny_root, tmp_path, capsys):
    """Before, ``{"hidden_size": 384, "hidden_size": 96}`` trained a 96-wide model (json keeps the last key
    silently); a predictions entry giving ``trajectory`` twice was scored on the second."""
    config = tmp_path / "model.json"
    config.write_text('{"hidden_size": 96, "num_heads": 2, "hidden_size": 64}')
    out = tmp_path / "run"
    argv = ["train", "--data-root", str(tiny_root), "--config", str(config), "--iters", "2", "--no-progress",
            "--out", str(out)]
    assert main(argv) == 2
    _one_line(capsys, f"{config}: malformed JSON: the key 'hidden_size' appears twice in one object")
    assert not out.exists()
    preds = _baseline(tiny_root, tmp_path / "preds.json")
    entries = json.loads(preds.read_text())
    text = json.dumps(entries)
    first = json.dumps(entries[0])
    twice = first[:-1] + ', "trajectory": ' + json.dumps(entries[0]["trajectory"][:1]) + "}"
    preds.write_text(text.replace(first, twice, 1))
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds)]) == 2
    _one_line(capsys, f"{preds}: malformed JSON: the key 'trajectory' appears twice")


def test_a_device_named_as_config_is_a_file_not_an_unknown_preset(tiny_root, tmp_path, capsys):
    out = tmp_path / "run"
    for spec, needle in (("/dev/null", "/dev/null: is a device, not a file"),
                         (str(tmp_path), f"{tmp_path}: is a directory, not a JSON file")):
        argv = ["train", "--data-root", str(tiny_root), "--config", spec, "--iters", "2", "--no-progress", "--out",
                str(out)]
        assert main(argv) == 2
        line = _one_line(capsys, needle)
        assert "unknown preset" not in line and not out.exists()


def test_evaluate_refuses_an_against_file_before_printing_any_score(tiny_root, tmp_path, capsys):
    """Before, the --preds table was printed (stdout), then --against was refused with exit 2."""
    preds = _baseline(tiny_root, tmp_path / "preds.json")
    part = tmp_path / "part.json"
    part.write_text(json.dumps(json.loads(preds.read_text())[:1]))
    capsys.readouterr()
    out = tmp_path / "scores.json"
    argv = ["evaluate", "--data-root", str(tiny_root), "--preds", str(preds), "--against", str(part), "--out", str(out)]
    assert main(argv) == 2
    assert capsys.readouterr().out == ""
    assert main(argv) == 2
    _one_line(capsys, f"{part} [", "no prediction for")
    assert not out.exists()


def test_distill_resume_of_a_train_run_or_of_nothing_names_what_it_is(trained_run, tmp_path, capsys):
    """The tenth round's one failure of the new record reading: ``distill --resume --out TRAIN_RUN`` said "no
    teachers.json there ... name its --teacher" (naming one then led to the other kind's refusal)."""
    before = _snapshot(trained_run)
    (tmp_path / "file").write_text("x")
    for out, needle in ((trained_run, "holds a qad train output, not a distillation to continue"),
                        (tmp_path / "nowhere", "no such folder"), (tmp_path / "file", "is not a folder")):
        assert main(["distill", "--resume", "--out", str(out), "--no-progress"]) == 2
        _one_line(capsys, f"--resume {out}: {needle}")
    assert _snapshot(trained_run) == before and not (tmp_path / "nowhere").exists()


def test_a_huge_record_id_is_shortened_in_the_error_line(tiny_root, tmp_path, capsys):
    """Before, a predictions entry with a 10-MB instr_id was refused in a 10-MB line (the id echoed whole)."""
    preds = _baseline(tiny_root, tmp_path / "preds.json")
    entries = json.loads(preds.read_text())
    entries[0]["instr_id"] = "x" * 100_000
    preds.write_text(json.dumps(entries))
    capsys.readouterr()
    assert main(["evaluate", "--data-root", str(tiny_root), "--preds", str(preds)]) == 2
    line = _one_line(capsys, f"{preds} [xxx", "... (100000 characters)]", "not an episode of this split")
    assert len(line) < 400


def test_a_nul_byte_in_a_record_is_refused_naming_the_file(tiny_root, tmp_path, capsys, distilling):  # noqa: F811
    """A JSON ``"\\u0000"`` in a name a record gives: before, a train config's ``train_splits`` entry reached
    os.stat's ValueError (a traceback); a teachers.json naming one is a damaged record."""
    config = tmp_path / "recipe.json"
    config.write_text(json.dumps({"train_splits": ["x\x00.json"]}))
    out = tmp_path / "run"
    argv = ["train", "--data-root", str(tiny_root), "--train-config", str(config), "--iters", "2", "--no-progress",
            "--out", str(out)]
    assert main(argv) == 2
    _one_line(capsys, f"{config}: train_splits", "a name without control characters")
    assert not out.exists()
    teacher = _checkpoint(tmp_path / "teacher")
    done = tmp_path / "done"
    assert main(distilling(done, teacher)) == 0
    part = tmp_path / "part"
    _stopped_after_pretraining(done, part)
    (part / "teachers.json").write_text(json.dumps({"pretrain": "/a\x00b", "finetune": "/a\x00b"}))
    before = _snapshot(part)
    assert main(["distill", "--resume", "--out", str(part), "--no-progress"]) == 2
    _one_line(capsys, "teachers.json [finetune]: finetune names no teacher checkpoint (a damaged record)")
    assert _snapshot(part) == before


def test_predict_with_an_onnx_file_instead_of_an_export_folder_says_so(trained_run, tiny_root, tmp_path, capsys):
    """Before: "FILE/onnx_export.json: Not a directory" (the OS's words for the sidecar looked up under a file)."""
    graph = tmp_path / "navigate.onnx"
    graph.write_bytes(b"not a folder")
    out = tmp_path / "preds.json"
    argv = ["predict", "--run", str(trained_run), "--data-root", str(tiny_root), "--onnx", str(graph),
            "--out", str(out)]
    assert main(argv) == 2
    line = _one_line(capsys, f"{graph}: a file, not a qad ONNX export folder")
    assert "Not a directory" not in line and not out.exists() and graph.read_bytes() == b"not a folder"
