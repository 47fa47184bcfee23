"""Cross-cutting promises of docs/reliability.md that no single module owns."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from qad.cli import main

SRC = Path(__file__).resolve().parents[1] / "src" / "qad"


def _deep(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize("where", ["predictions", "annotations", "train config"])
def test_json_nested_too_deeply_is_one_line_exit_2(tiny_root, tmp_path, capsys, where):
    bad = tmp_path / "deep.json"
    bad.write_text(_deep(200_000))
    if where == "predictions":
        argv = ["evaluate", "--data-root", str(tiny_root), "--preds", str(bad)]
    elif where == "annotations":
        (tiny_root / "R2R" / "R2R_val_unseen.json").write_text(_deep(200_000))
        bad = tiny_root / "R2R" / "R2R_val_unseen.json"
        argv = ["baseline", "--agent", "stop", "--data-root", str(tiny_root), "--out", str(tmp_path / "o.json")]
    else:
        argv = ["train", "--data-root", str(tiny_root), "--train-config", str(bad), "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "nested too deeply" in err[0]
    assert not (tmp_path / "o.json").exists() and not (tmp_path / "run").exists()


def test_nothing_is_loaded_with_pickle():
    """No pickle-based loader anywhere in the package: torch.load, pickle/dill/joblib, numpy with allow_pickle."""
    offences = []
    for path in SRC.rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom) else [])
                if any(n and n.split(".")[0] in ("pickle", "dill", "joblib", "cloudpickle") for n in names):
                    offences.append(f"{path}:{node.lineno} imports {names}")
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                owner = ast.unparse(node.func.value)
                if node.func.attr == "load" and owner == "torch":
                    offences.append(f"{path}:{node.lineno} torch.load")
                for kw in node.keywords:
                    pickle_off = isinstance(kw.value, ast.Constant) and kw.value.value is False
                    if kw.arg == "allow_pickle" and not pickle_off:
                        offences.append(f"{path}:{node.lineno} allow_pickle")
                if node.func.attr == "load" and owner in ("np", "numpy") and \
                        not any(kw.arg == "allow_pickle" for kw in node.keywords):
                    offences.append(f"{path}:{node.lineno} np.load without allow_pickle=False")
    assert offences == []


def test_a_checkpoint_with_a_pickle_beside_it_is_not_read(tiny_root, tmp_path, capsys):
    """A run folder holding only a pickled state dict (a `.pt`/`.bin` file) is no checkpoint to qad."""
    run = tmp_path / "run" / "best"
    run.mkdir(parents=True)
    (run / "pytorch_model.bin").write_bytes(b"\x80\x04not really")
    (run / "config.json").write_text(json.dumps({}))
    code = main(["predict", "--run", str(tmp_path / "run"), "--data-root", str(tiny_root),
                 "--out", str(tmp_path / "p.json")])
    assert code == 2 and "model.safetensors" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()
