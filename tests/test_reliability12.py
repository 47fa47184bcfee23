"""Reliability, twelfth pass: the eleventh round's open item and the twelfth hostile round's failures, one test per
class (what survives on disk and the one line printed)."""

from __future__ import annotations

import subprocess
import sys

from qad.cli import main
from test_reliability9 import _checkpoint


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_killed_exports_temporary_folder_is_removed_by_the_next_export(tmp_path, monkeypatch):
    """Before, a SIGKILLed ``qad export onnx`` left its ``.NAME.tmpPID`` folder (graphs of megabytes) beside the
    output and no later export removed it. The next export into that place removes the temporaries of PIDs that no
    longer run; a live process's and anything not named so are left."""
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    run = _checkpoint(tmp_path / "run")
    out = tmp_path / "onnx"
    dead = tmp_path / f".onnx.tmp{_dead_pid()}"
    live = tmp_path / ".onnx.tmp1"                                      # PID 1 runs
    mine = [tmp_path / ".onnx.tmpold", tmp_path / ".onnx.tmp", tmp_path / ".other.tmp99999999"]
    for folder in (dead, live, *mine):
        folder.mkdir()
        (folder / "navigate.onnx").write_bytes(b"half a graph")
    assert main(["export", "onnx", "--run", str(run), "--out", str(out)]) == 0
    assert (out / "onnx_export.json").is_file() and not dead.exists()
    assert live.is_dir() and all((f / "navigate.onnx").read_bytes() == b"half a graph" for f in (live, *mine))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".onnx.tmp")) == [
        ".onnx.tmp", ".onnx.tmp1", ".onnx.tmpold"]
