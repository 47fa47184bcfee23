"""Reliability, twelfth pass: the eleventh round's open item and the twelfth hostile round's failures, one test per
class (what survives on disk and the one line printed)."""

from __future__ import annotations

import subprocess
import sys

from qad.cli import main
from test_reliability3 import _one_line, _snapshot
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


def test_an_output_over_a_runs_lock_is_refused(tiny_root, tmp_path, capsys):
    """Before, ``qad baseline --out RUN/.lock`` wrote its predictions as the run's lock with exit 0: over a live
    run's lock it let a second run in, and the next run took the file over as a stale lock and removed it."""
    from test_reliability11 import _pretrained

    run = _pretrained(tiny_root, tmp_path)
    before = _snapshot(run)
    assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(run / ".lock")]) == 2
    _one_line(capsys, f"--out {run / '.lock'}: is the lock of the qad train output {run}; choose another output")
    assert _snapshot(run) == before and not (run / ".lock").exists()


def test_an_output_inside_an_onnx_export_is_refused(tiny_root, tmp_path, capsys, monkeypatch):
    """Before, ``qad bench efficiency --out EXPORT/onnx_export.json`` replaced the export's sidecar (the export no
    longer loaded) and ``qad viz trajectory --out EXPORT/x.png`` wrote a picture that the next export into that place
    removed with the folder, both with exit 0."""
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    export = tmp_path / "onnx"
    assert main(["export", "onnx", "--run", str(_checkpoint(tmp_path / "run")), "--out", str(export)]) == 0
    (tmp_path / "log.jsonl").write_text('{"iter": 1, "loss": 1.0}\n{"iter": 2, "loss": 0.5}\n')
    before = _snapshot(export)
    for argv, out in (
        (["baseline", "--agent", "stop", "--data-root", str(tiny_root)], export / "onnx_export.json"),
        (["viz", "curves", "--log", str(tmp_path / "log.jsonl")], export / "curves.png"),
    ):
        assert main([*argv, "--out", str(out)]) == 2
        _one_line(capsys, f"--out {out}: lies in {export}, a qad ONNX export, replaced whole at its next export")
        assert _snapshot(export) == before


def test_an_onnx_sidecar_that_lies_about_its_config_or_repeats_a_key_is_refused(tiny_root, tmp_path, capsys,
                                                                                  monkeypatch):
    """Before, an export whose onnx_export.json config was edited (hidden_size 32 made 64, the graphs' and the
    weights' digests still right) was loaded and failed in the rollout (a RuntimeError traceback of tensor
    shapes), and a sidecar giving a key twice was read keeping the last; ``predict --onnx EXPORT --int8`` said to
    give --int8 with --backend onnxruntime, which --onnx refuses in turn."""
    import json

    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    run, export, preds = _checkpoint(tmp_path / "run"), tmp_path / "onnx", tmp_path / "preds.json"
    assert main(["export", "onnx", "--run", str(run), "--out", str(export)]) == 0
    sidecar = export / "onnx_export.json"
    good = sidecar.read_text()

    def predict(*more):
        return main(["predict", "--onnx", str(export), "--run", str(run), "--data-root", str(tiny_root),
                     "--sample", "2", "--out", str(preds), *more])

    meta = json.loads(good)
    meta["config"]["hidden_size"] *= 2
    sidecar.write_text(json.dumps(meta))
    assert predict() == 2
    _one_line(capsys, f"--onnx {export}: an export of another model config than {run}'s")
    sidecar.write_text(good.replace('"opset"', '"opset": 16, "opset"', 1))
    assert predict() == 2
    _one_line(capsys, f"{sidecar}: not valid JSON", "'opset' appears twice")
    sidecar.write_text(good)
    assert predict("--int8") == 2
    _one_line(capsys, "--onnx runs that export as it is: leave out --int8")
    assert not preds.exists() and sidecar.read_text() == good
    assert predict() == 0 and preds.is_file()


def test_evaluate_against_a_file_of_other_episodes_is_refused_before_any_table(tiny_root, tmp_path, capsys):
    """Before, ``qad evaluate --only-present --preds A --against B`` with B holding half of A's episodes printed A's
    table, then failed in the comparison with 'paired comparison: 270 against 135 episodes' (no file named)."""
    import json

    full, half = tmp_path / "full.json", tmp_path / "half.json"
    assert main(["baseline", "--agent", "shortest", "--data-root", str(tiny_root), "--out", str(full)]) == 0
    preds = json.loads(full.read_text())
    half.write_text(json.dumps(preds[: len(preds) // 2]))
    capsys.readouterr()
    argv = ["evaluate", "--data-root", str(tiny_root), "--only-present", "--preds", str(full), "--against", str(half)]
    assert main(argv) == 2
    line = _one_line(capsys, f"--against {half}: scores {len(preds) // 2} episodes and --preds {full} {len(preds)}",
                     "a paired comparison needs the same episodes in both")
    assert json.loads(half.read_text()) == preds[: len(preds) // 2] and line
    assert main(["evaluate", "--data-root", str(tiny_root), "--only-present", "--preds", str(full), "--against",
                 str(half), "--out", str(tmp_path / "r.json")]) == 2
    assert capsys.readouterr().out == "" and not (tmp_path / "r.json").exists()   # no table printed before it


def test_an_output_over_a_demos_report_is_refused(tiny_root, tmp_path, capsys):
    """Before, ``qad baseline --out DEMO/report.html`` replaced a demo's report with its predictions, exit 0 (only
    the demo's results.json, its records and its episode pages were refused)."""
    import json

    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "results.json").write_text(json.dumps({"targets": [], "made": "2026-12-25"}))
    for name in ("report.html", "report.md"):
        (demo / name).write_text("<html>the demo's report</html>")
    before = _snapshot(demo)
    for name in ("report.html", "report.md"):
        out = demo / name
        assert main(["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(out)]) == 2
        _one_line(capsys, f"--out {out}: is a file of the qad demo output {demo}; choose another output")
    assert _snapshot(demo) == before
