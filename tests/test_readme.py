"""Every example command of the README runs (on the tiny root, with tiny budgets)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
TINY_BUDGET = {"--iters": "2", "--presets": "student-small"}


def readme_commands() -> list[list[str]]:
    """The ``qad ...`` lines of the README's bash blocks, as argument lists (``qad`` dropped)."""
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    commands = []
    for block in blocks:
        for line in block.splitlines():
            line = line.split("#")[0].strip()
            if line.startswith("qad "):
                commands.append(shlex.split(line)[1:])
    return commands


def shrink(argv: list[str], root: Path, instr_id: str) -> list[str]:
    """Point a README command at the tiny root and give it a tiny budget."""
    out, i = [], 0
    while i < len(argv):
        arg = {"../shared/data": str(root), "4332_0": instr_id}.get(argv[i], argv[i])
        i += 1
        if arg in TINY_BUDGET:                      # replace the flag's values by the tiny budget
            out += [arg, TINY_BUDGET[arg]]
            while i < len(argv) and not argv[i].startswith("--"):
                i += 1
            continue
        out.append(arg)
    if argv[:1] in (["pretrain"], ["train"], ["distill"]):
        out += ["--batch-size", "2", "--val-every", "2", "--val-max-episodes", "2", "--no-progress"]
    if argv[:2] == ["bench", "efficiency"]:
        out += ["--repeats", "2", "--warmup", "1"]
    if argv[:2] == ["bench", "env"]:
        out += ["--batches", "2"]
    if argv[:2] == ["world", "build"]:
        out = ["world", "build", "--size", "small", "--out", "data/world-small", "--no-features"]
    return out


def test_readme_lists_the_commands_a_user_needs():
    names = {tuple(c[:2]) if c[0] in ("bench", "viz", "export", "features", "world") else (c[0],)
             for c in readme_commands()}
    for needed in [("pretrain",), ("train",), ("distill",), ("predict",), ("evaluate",), ("baseline",),
                   ("bench", "efficiency"), ("export", "onnx"), ("viz", "trajectory")]:
        assert needed in names, needed


@pytest.mark.slow
def test_every_readme_command_runs(tiny_root, tmp_path, monkeypatch):
    """In one process (each command's own process would spend ~10 s importing torch and transformers);
    the first command also runs as a user types it, through the installed ``qad`` script."""
    from qad.cli import main

    instr_id = json.loads((tiny_root / "R2R" / "R2R_val_unseen.json").read_text())[0]["path_id"]
    monkeypatch.chdir(tmp_path)
    commands = [shrink(argv, tiny_root, f"{instr_id}_0") for argv in readme_commands()]
    script = Path(sys.executable).with_name("qad")
    launcher = [str(script)] if script.exists() else [sys.executable, "-m", "qad"]   # not pip-installed: the module
    proc = subprocess.run([*launcher, *commands[0]], env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"qad {' '.join(commands[0])}\n{proc.stderr[-2000:]}"
    for args in commands[1:]:
        assert main(args) == 0, f"qad {' '.join(args)}"
