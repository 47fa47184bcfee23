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
        substitutes = {"../shared/data": str(root), "data/world-full": "data/world-small", "4332_0": instr_id}
        arg = substitutes.get(argv[i], argv[i])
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


def _opt(args: list[str], flag: str, default=None):
    return args[args.index(flag) + 1] if flag in args else default


def _episodes(root, dataset: str, split: str):
    from qad.data.annotations import load_episodes
    from qad.data.graph import GraphStore

    graphs = GraphStore(root)
    return graphs, load_episodes(root, dataset, split, graphs)


def _scores(root, dataset: str, split: str, preds: Path, protocol: str = "official") -> dict:
    """The summary of a predictions file, scored here episode by episode under ``protocol`` (rates in %)."""
    from qad.eval.metrics import score_episode

    graphs, episodes = _episodes(root, dataset, split)
    records = {r["instr_id"]: r for r in json.loads(preds.read_text())}
    assert set(records) == {e.instr_id for e in episodes}, preds
    rows = []
    for ep in episodes:
        walk = [t[0] for t in records[ep.instr_id]["trajectory"]]
        graph = graphs[ep.scan]
        assert walk[0] == ep.start and all(a == b or graph.is_edge(a, b) for a, b in zip(walk, walk[1:]))
        pred_objid = records[ep.instr_id].get("pred_objid")
        rows.append(score_episode(graph, ep, walk, pred_objid=pred_objid, protocol=protocol))
    return {k: 100.0 * sum(r[k] for r in rows) / len(rows) for k in rows[0] if k in ("sr", "spl", "osr", "rgs")} | {
        "ne": sum(r["ne"] for r in rows) / len(rows), "num_episodes": len(rows)}


def _printed_table(text: str) -> dict:
    """The first ``TL NE SR ...`` header of ``qad evaluate``'s output and the line under it."""
    lines = text.splitlines()
    i = next(i for i, line in enumerate(lines) if line.split()[:3] == ["TL", "NE", "SR"])
    return dict(zip(lines[i].split(), map(float, lines[i + 1].split())))


def _check_run(run: Path, text: str, stage: str, iters: int) -> None:
    state = json.loads((run / "last" / "trainer_state.json").read_text())
    assert state["iter"] == iters == state["train_config"]["iters"]
    best = state["best"]
    assert (run / "best" / "model.safetensors").exists()
    assert (f"{stage}: {iters} iterations" in text and f"run in {run}" in text
            and f"best at iter {best['iter']}: SR {best['metrics']['sr']:.2f} SPL {best['metrics']['spl']:.2f}" in text)


def _not_blank(picture: Path) -> None:
    from PIL import Image

    pixels = Image.open(picture).convert("L")
    assert pixels.size[0] > 200 and pixels.getextrema()[0] < pixels.getextrema()[1], picture


def check_output(args: list[str], text: str, root: Path, datasets: dict) -> None:
    """What a README command printed and wrote, against values worked out here from its files."""
    name = " ".join(args[:2]) if args[0] in ("bench", "viz", "export", "features", "world") else args[0]
    out = Path(_opt(args, "--out", "")) if "--out" in args else None
    dataset, split = _opt(args, "--dataset", "r2r"), _opt(args, "--split", "val_unseen")
    if name == "features build":
        from qad.data.features import FeatureStore

        views = Path(re.search(r"views:\s+(\S+)", text).group(1))
        objects = Path(re.search(r"objects:\s+(\S+)", text).group(1))
        assert objects.exists() and FeatureStore(views).get("scanA", "a0").shape[0] == 36
    elif name == "world build":
        conn = sorted((out / "connectivity").glob("*_connectivity.json"))
        included = sum(r["included"] for f in conn for r in json.loads(f.read_text()))
        assert f"{len(conn)} houses" in text and f"{included} viewpoints" in text
        for ds, folder, stem in (("r2r", "R2R", "R2R_"), ("reverie", "REVERIE", "REVERIE_")):
            counts = {sp: len(json.loads((out / folder / f"{stem}{sp}.json").read_text()))
                      for sp in ("test", "train", "val_seen", "val_unseen")}
            line = next(line for line in text.splitlines() if line.split()[:1] == [ds])
            assert all(f"{sp} {n}" in line for sp, n in counts.items()), (line, counts)
    elif name == "pretrain":
        _check_run(out, text, "pretrain", int(_opt(args, "--iters")))
    elif name == "train":
        if "--resume" in args:    # a finished run resumed: nothing more to train, the same best reported
            state = json.loads((out / "last" / "trainer_state.json").read_text())
            _check_run(out, text, "train", state["train_config"]["iters"])
        else:
            _check_run(out, text, "train", int(_opt(args, "--iters")))
            datasets[str(out)] = dataset
            if "--init" in args:   # the pretrained run's model
                init = json.loads((Path(_opt(args, "--init")) / "best" / "config.json").read_text())
                assert json.loads((out / "best" / "config.json").read_text()) == init
    elif name == "distill":
        _check_run(out / "finetune", text, "distill", int(_opt(args, "--iters")))
        assert "distill-pretrain: " in text and (out / "best" / "model.safetensors").exists()
        datasets[str(out)] = dataset
    elif name == "predict":
        ds = datasets[_opt(args, "--run")]
        mine = _scores(root, ds, split, out)
        assert f"wrote {mine['num_episodes']} predictions to {out} (SR {mine['sr']:.2f} SPL {mine['spl']:.2f})" in text
        assert all(("pred_objid" in r) == (ds == "reverie") for r in json.loads(out.read_text()))
        datasets[str(out)] = ds
    elif name == "evaluate":
        preds, protocol = Path(_opt(args, "--preds")), _opt(args, "--protocol", "official")
        mine = _scores(root, dataset, split, preds, protocol)
        assert f"{dataset} {split}: {mine['num_episodes']} episodes, {protocol} protocol" in text
        printed = _printed_table(text)
        for key in ("SR", "SPL", "OSR", "NE") + (("RGS",) if dataset == "reverie" else ()):
            assert printed[key] == pytest.approx(mine[key.lower()], abs=0.006), key
        if out is not None:
            summary = json.loads(out.read_text())["summary"]
            assert summary["sr"] == pytest.approx(mine["sr"]) and summary["spl"] == pytest.approx(mine["spl"])
        if "--against" in args:   # SR of both files and their difference
            other = _scores(root, dataset, split, Path(_opt(args, "--against")), protocol)
            row = next(line.split() for line in text.splitlines() if line.split()[:1] == ["SR"])
            assert [float(v) for v in row[1:4]] == pytest.approx(
                [mine["sr"], other["sr"], mine["sr"] - other["sr"]], abs=0.006), row
    elif name == "baseline":
        agent = _opt(args, "--agent")
        graphs, episodes = _episodes(root, dataset, split)
        records = json.loads(out.read_text())
        assert f"wrote {len(episodes)} {agent} predictions to {out}" in text
        assert sorted(r["instr_id"] for r in records) == sorted(e.instr_id for e in episodes)
        mine = _scores(root, dataset, split, out)
        if agent.startswith("oracle"):   # the shortest route: navigation solved
            assert mine["sr"] == pytest.approx(100.0) and mine["spl"] == pytest.approx(100.0)
        else:                            # a random walk of a few moves
            assert all(len(r["trajectory"]) > 1 for r in records)
    elif name == "bench efficiency":
        from qad.models import Navigator, get_config

        rows = json.loads(out.read_text())["models"]
        for preset in args[args.index("--presets") + 1:]:
            if preset.startswith("--"):
                break
            params = sum(p.numel() for p in Navigator(get_config(preset)).parameters())
            assert rows[preset]["params"] == params
            assert re.search(rf"\| {re.escape(preset)} \| \w+ \| {params / 1e6:.2f} \|", text), preset
    elif name == "bench env":
        result = json.loads(text.strip().splitlines()[-1])
        assert result["split"] == split and result["data_root"] == str(root) and result["agent_steps"] > 0
    elif name in ("viz trajectory", "viz curves"):
        assert f"wrote {out}" in text
        _not_blank(out)
    elif name == "export onnx":
        from qad.export.onnx import SIDECAR

        meta = json.loads((out / SIDECAR).read_text())
        run = Path(_opt(args, "--run"))
        assert meta["config"] == json.loads((run / "best" / "config.json").read_text())
        assert all((out / g["file"]).stat().st_size > 0 for g in meta["graphs"].values())
        assert f"to {out}" in text
    else:
        raise AssertionError(f"no output check for the README command {name!r}: add one")


@pytest.mark.slow
def test_every_readme_command_runs(tiny_root, tmp_path, monkeypatch, capsys):
    """In one process (each command's own process would spend ~10 s importing torch and transformers);
    the first command also runs as a user types it, through the installed ``qad`` script. Each command's
    output and files are checked against values worked out from its inputs and outputs."""
    from qad.cli import main

    instr_id = json.loads((tiny_root / "R2R" / "R2R_val_unseen.json").read_text())[0]["path_id"]
    monkeypatch.chdir(tmp_path)
    commands = [shrink(argv, tiny_root, f"{instr_id}_0") for argv in readme_commands()]
    script = Path(sys.executable).with_name("qad")
    launcher = [str(script)] if script.exists() else [sys.executable, "-m", "qad"]   # not pip-installed: the module
    proc = subprocess.run([*launcher, *commands[0]], env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"qad {' '.join(commands[0])}\n{proc.stderr[-2000:]}"
    datasets: dict[str, str] = {}
    check_output(commands[0], proc.stdout + proc.stderr, tiny_root, datasets)
    for args in commands[1:]:
        assert main(args) == 0, f"qad {' '.join(args)}"
        captured = capsys.readouterr()
        check_output(args, captured.out + captured.err, tiny_root, datasets)


def test_readme_python_example_runs(tiny_root, tmp_path, monkeypatch):
    """The README's Python block, on the tiny root with 2 iterations: a teacher, its student, their scores."""
    block = re.search(r"```python\n(.*?)```", README.read_text(), flags=re.S).group(1)
    line = 'root, iters = "../shared/data", 300'
    assert line in block
    code = block.replace(line, f"root, iters = {str(tiny_root)!r}, 2")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    from qad.models import Navigator

    assert isinstance(scope["student"], Navigator) and scope["student"].config.hidden_size == 128
    preds = json.loads((tmp_path / "runs" / "py-student.json").read_text())
    assert {r["instr_id"] for r in preds} == {e.instr_id for e in _episodes(tiny_root, "r2r", "val_unseen")[1]}
    assert Navigator.from_pretrained(tmp_path / "runs" / "py-teacher").config.hidden_size == 384  # a run folder
