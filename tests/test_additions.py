"""``qad bench additions`` at a smoke-test budget: the runs, the table, reuse, refusals."""

import json
import shutil

import pytest

from qad.cli import main


@pytest.fixture
def tiny_presets(monkeypatch):
    """The presets shrunk to tiny widths (the plumbing is the same, the runs cost a fraction)."""
    from qad.models import get_config
    from qad.train import runs
    from test_train import TINY_MODEL

    real = runs.model_config
    monkeypatch.setattr(
        runs, "model_config", lambda spec: real(spec) if str(spec).endswith(".json") else get_config(spec, **TINY_MODEL)
    )


def _files(root) -> dict:
    return {
        str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_bench_additions_table_reuse_and_refusals(tiny_root, tmp_path, tiny_presets, capsys):
    from qad.data.annotations import load_episodes
    from qad.data.graph import GraphStore
    from qad.eval.compare import paired_comparison
    from qad.eval.evaluator import evaluate, load_predictions
    from qad.models.config import PAPER_SWITCHES

    out = tmp_path / "additions"
    argv = [
        "bench",
        "additions",
        "--data-root",
        str(tiny_root),
        "--out",
        str(out),
        "--iters",
        "2",
        "--batch-size",
        "2",
        "--seed",
        "0",
        "--additions",
        "state_scoring",
        "query_norm",
        "--max-episodes",
        "4",
        "--val-max-episodes",
        "2",
        "--resamples",
        "200",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    names = ["paper", "state_scoring", "query_norm", "all"]
    for name in names:
        assert (out / name / "last" / "trainer_state.json").exists(), name
        assert (out / name / "best" / "model.safetensors").exists(), name
        assert (out / "preds" / f"{name}.json").exists(), name
    result = json.loads((out / "additions.json").read_text())
    rows = {r["name"]: r for r in result["rows"]}
    assert [r["name"] for r in result["rows"]] == names
    md = (out / "additions.md").read_text()
    assert "| variant |" in md and result["markdown"] in md and result["markdown"] in printed
    assert f"Data root {tiny_root}, dataset r2r, split val_unseen" in md and "official protocol" in md
    for title in ("paper (teacher-paper-small)", "+ state_scoring", "+ query_norm", "all additions (teacher-small)"):
        assert f"| {title} |" in md

    # each addition's config differs from the baseline's in exactly its switch; all = every switch on
    configs = {n: json.loads((out / "configs" / f"{n}.json").read_text()) for n in names}
    for name in ("state_scoring", "query_norm"):
        changed = {k for k in configs["paper"] if configs[name][k] != configs["paper"][k]}
        assert changed == {name}
        trained = json.loads((out / name / "best" / "config.json").read_text())
        assert trained[name] is True and all(not trained[k] for k in PAPER_SWITCHES if k != name)
    assert all(configs["all"][k] for k in PAPER_SWITCHES) and not any(configs["paper"][k] for k in PAPER_SWITCHES)
    assert rows["paper"]["on"] == [] and rows["query_norm"]["on"] == ["query_norm"]

    # equal budgets; the scores are those of the written predictions; diffs are a - b of the rows
    episodes = load_episodes(tiny_root, "r2r", "val_unseen")[:4]
    graphs = GraphStore(tiny_root)
    scored = {n: evaluate(graphs, episodes, load_predictions(out / "preds" / f"{n}.json")) for n in names}
    for name, row in rows.items():
        assert row["iters"] == 2 and row["num_episodes"] == 4 and row["train_seconds"] > 0
        for k in ("sr", "spl", "ndtw", "ne"):
            assert row[k] == pytest.approx(scored[name]["summary"][k]), (name, k)
        if name == "paper":
            assert "sr_diff" not in row
            continue
        for k in ("sr", "spl"):
            assert row[f"{k}_diff"] == pytest.approx(row[k] - rows["paper"][k]), (name, k)
            assert row[f"{k}_lo"] <= row[f"{k}_diff"] + 1e-9 and row[f"{k}_diff"] <= row[f"{k}_hi"] + 1e-9
        assert 0 <= row["sr_p"] <= 1
        groups = [f"{ep.scan}/{ep.path_id}" for ep in episodes]  # what `qad evaluate --against` resamples
        same = paired_comparison(scored[name]["per_episode"], scored["paper"]["per_episode"], groups, resamples=200)
        assert (row["sr_lo"], row["sr_hi"], row["sr_p"]) == pytest.approx(
            (same["sr"]["lo"], same["sr"]["hi"], same["sr"]["p"])
        )

    # a second run trains and predicts nothing again
    before = _files(out)
    assert main(argv) == 0
    log = capsys.readouterr().out
    assert "training " not in log and "resuming " not in log and "predicting " not in log
    assert log.count("reusing ") == 2 * len(names)
    after = _files(out)
    assert {k: v for k, v in after.items() if not k.startswith(("additions.", "configs/"))} == {
        k: v for k, v in before.items() if not k.startswith(("additions.", "configs/"))
    }
    assert json.loads((out / "additions.json").read_text())["rows"][1]["sr"] == rows["state_scoring"]["sr"]

    # other budgets on the same --out are refused, not silently reused
    assert main([*argv[: argv.index("--iters")], "--iters", "3", *argv[argv.index("--iters") + 2 :]]) == 2
    assert "other training options" in capsys.readouterr().err
    other_root = tmp_path / "other_root"
    shutil.copytree(tiny_root, other_root)
    assert main([*argv[:3], str(other_root), *argv[4:]]) == 2
    assert "was trained on" in capsys.readouterr().err


def test_bench_additions_refuses_bad_input_in_one_line(tiny_root, tmp_path, capsys):
    common = ["bench", "additions", "--out", str(tmp_path / "out"), "--iters", "1"]
    for extra, message in (
        (
            ["--data-root", str(tiny_root), "--additions", "state_scoring", "warp_drive"],
            "unknown addition(s) warp_drive",
        ),
        (["--data-root", str(tiny_root), "--additions", "obj_text_match"], "goal datasets only"),
        (["--data-root", str(tmp_path / "nowhere")], "not a directory"),
    ):
        assert main([*common, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "out").exists()
