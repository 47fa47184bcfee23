"""Reliability, tenth pass: the ninth pass's open items (a viewer loading both models before it refuses an unknown
episode, a resumed distillation that needed its --teacher typed again, a NUL byte in an argument) and the tenth
hostile round's failures, one test per class."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from qad.cli import main
from test_reliability3 import _one_line, _snapshot
from test_reliability9 import _checkpoint, distilling  # noqa: F401  (a fixture)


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
