"""The end-to-end pipelines at a smoke-test budget."""

import json

import pytest
import torch

from qad.pipeline import TABLES, _slug, run_reproduce


def _greedy_scores(run, root, max_steps: int) -> dict:
    """SR and SPL (%) of a run's best weights on val_unseen, rolled out and scored here, not by the pipeline."""
    from qad.agent.rollout import rollout
    from qad.env import NavEnv
    from qad.eval.metrics import score_episode
    from qad.train.data import load_data
    from qad.train.runs import load_run_model

    data = load_data(root, "r2r", ["val_unseen"])
    episodes = data.splits["val_unseen"]
    with torch.no_grad():
        res = rollout(load_run_model(run), NavEnv(data.graphs, data.features, max_steps=max_steps), episodes,
                      data.tokenizer, mode="argmax")
    scores = [score_episode(data.graphs[ep.scan], ep, [t[0] for t in traj["trajectory"]])
              for ep, traj in zip(episodes, res.trajectories)]
    return {k: 100.0 * sum(s[k] for s in scores) / len(scores) for k in ("sr", "spl")}


def _files(root) -> dict:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_reproduce_writes_every_table_row(tiny_root, tmp_path, monkeypatch):
    """Every table row through train, distill, evaluate and efficiency; the presets shrunk to tiny widths
    (the plumbing is the same, the 25 runs cost a fraction)."""
    from qad.models import get_config
    from qad.train import runs
    from test_train import TINY_MODEL

    real_model_config = runs.model_config
    monkeypatch.setattr(runs, "model_config", lambda spec: real_model_config(spec) if spec.endswith(".json")
                        else get_config(spec, **TINY_MODEL))
    student = tmp_path / "student-tiny.json"
    student.write_text(get_config("student-small", **TINY_MODEL).to_json())
    tables = run_reproduce(tiny_root, tmp_path / "repro", budget="tiny", seeds=(0,), student_preset=str(student),
                           log=lambda msg: None)
    assert set(tables) == set(TABLES)
    n_episodes = 9                                   # val_unseen: 3 paths x 3 instructions
    for title, rows in tables.items():
        assert [r["model"] for r in rows] == TABLES[title]
        for row in rows:
            successes = row["sr"] * n_episodes / 100     # one seed: a whole number of successful episodes
            assert successes == pytest.approx(round(successes), abs=0.01), row
            assert row["spl"] <= row["sr"] + 1e-9 and row["osr"] >= row["sr"] - 1e-9, row
            assert row["gflops"] > 0 and row["steps_per_s"] > 0
    rows = {r["model"]: r for rows in tables.values() for r in rows}
    for name in ("teacher (QAD)", "student (NTD + KL)"):
        mine = _greedy_scores(tmp_path / "repro" / "seed0" / _slug(name), tiny_root, 15)
        assert rows[name]["sr"] == pytest.approx(mine["sr"], abs=0.01), name
        assert rows[name]["spl"] == pytest.approx(mine["spl"], abs=0.01), name
    config = json.loads((tmp_path / "repro" / "seed0" / "teacher-w-o-iqa" / "best" / "config.json").read_text())
    assert config["hidden_size"] == TINY_MODEL["hidden_size"] and config["use_iqa"] is False
    saved = json.loads((tmp_path / "repro" / "tables.json").read_text())
    assert saved["tables"]["core ablations"][0]["model"] == "teacher (QAD)"
    assert "## distillation targets" in (tmp_path / "repro" / "tables.md").read_text()
    # a second run reuses every finished run: no run is trained again, no checkpoint or log is rewritten
    runs = tmp_path / "repro" / "seed0"
    before = _files(runs)
    assert any("/.ckpt/best." in k for k in before) and any(k.endswith("log.jsonl") for k in before)
    messages = []
    again = run_reproduce(tiny_root, tmp_path / "repro", budget="tiny", seeds=(0,), student_preset=str(student),
                          log=messages.append)
    assert _files(runs) == before
    reused = {m.split()[-1] for m in messages if m.startswith("reusing")}
    assert reused == {str(runs / p.name) for p in runs.iterdir() if not p.name.endswith("-pretrain")}
    assert not [m for m in messages if m.startswith(("training", "resuming", "distilling"))]
    assert [r["sr"] for r in again["core ablations"]] == [r["sr"] for r in tables["core ablations"]]


@pytest.mark.slow
def test_demo_runs_end_to_end_and_reuses_its_steps(tiny_root, tmp_path, capsys):
    from PIL import Image

    from qad.cli import main

    out = tmp_path / "demo"
    argv = ["demo", "--data-root", str(tiny_root), "--iters", "2", "--distill-iters", "2", "--out", str(out)]
    assert main(argv) == 0
    md = (out / "report.md").read_text()
    html = (out / "report.html").read_text()
    for section in ("Results (val_unseen)", "Targets", "A trajectory", "Accuracy vs cost", "Training curves"):
        assert section in md and section in html
    pictures = sorted((out / "figures").glob("*.png"))
    assert {p.stem for p in pictures} >= {"trajectory", "tradeoff", "curves_teacher", "curves_student",
                                          "curves_student_alone"}
    for picture in pictures:
        assert picture.name in md
        pixels = Image.open(picture).convert("L")
        assert pixels.size[0] > 200 and pixels.getextrema()[0] < pixels.getextrema()[1]   # not blank
    results = json.loads((out / "results.json").read_text())["results"]
    assert set(results) == {"teacher", "student", "student-alone", "random"}
    for name in ("teacher", "student", "student-alone"):
        run = out / name
        mine = _greedy_scores(run, tiny_root, 15)       # the reported numbers, recomputed from the weights
        assert results[name]["sr"] == pytest.approx(mine["sr"], abs=1e-6), name
        assert results[name]["spl"] == pytest.approx(mine["spl"], abs=1e-6), name
    assert results["random"]["num_episodes"] == 9 and results["random"]["spl"] <= results["random"]["sr"]
    before = {p: s for p, s in _files(out).items() if p.startswith(("teacher/", "student/", "student-alone/"))}
    assert any(p.endswith("log.jsonl") for p in before)
    capsys.readouterr()
    assert main(argv) == 0                              # the second run trains nothing again
    log = capsys.readouterr()
    assert "teacher: reused (0 s)" in log.out and "training teacher" not in log.out + log.err
    assert {p: s for p, s in _files(out).items() if p.startswith(("teacher/", "student/", "student-alone/"))} == before


@pytest.mark.slow
@pytest.mark.parametrize("dataset, metrics", [("soon", {"rgs", "rgspl", "spl"}), ("rxr", {"ndtw", "sdtw"})])
def test_world_goal_and_fidelity_tasks_train_distill_and_evaluate(tmp_path, dataset, metrics):
    """SOON-style and RxR-style data of the built-in world through train, distill, predict, evaluate."""
    from qad.cli import main
    from qad.data import world
    from qad.models import get_config
    from test_train import TINY_MODEL

    root = world.build_world(tmp_path / "world", seed=0, size="tiny")
    tiny = tmp_path / "tiny.json"
    tiny.write_text(get_config("student", **TINY_MODEL).to_json())
    common = ["--data-root", str(root), "--dataset", dataset, "--batch-size", "2", "--val-every", "2",
              "--val-max-episodes", "2", "--no-progress"]
    teacher, student = tmp_path / "teacher", tmp_path / "student"
    assert main(["train", *common, "--config", str(tiny), "--iters", "2", "--out", str(teacher)]) == 0
    assert main(["distill", *common, "--teacher", str(teacher), "--student-config", str(tiny), "--iters", "2",
                 "--pretrain-iters", "1", "--out", str(student)]) == 0
    state = json.loads((teacher / "last" / "trainer_state.json").read_text())
    assert metrics <= set(state["best"]["metrics"])
    if dataset == "rxr":   # checkpoints are chosen by path fidelity
        best = state["best"]
        assert best["score"] == [best["metrics"]["ndtw"], best["metrics"]["sdtw"]]
    preds, scores = tmp_path / "preds.json", tmp_path / "scores.json"
    assert main(["predict", "--run", str(student), "--split", "val_unseen", "--out", str(preds)]) == 0
    assert main(["evaluate", "--data-root", str(root), "--dataset", dataset, "--split", "val_unseen",
                 "--preds", str(preds), "--out", str(scores)]) == 0
    summary = json.loads(scores.read_text())["summary"]
    assert metrics <= set(summary) and summary["num_episodes"] > 0
    records = json.loads(preds.read_text())
    assert all(("pred_objid" in r) == (dataset == "soon") for r in records)


def test_predict_a_seeded_sample_of_a_split_and_score_only_it(tiny_root, tmp_path, capsys):
    from qad.cli import main
    from qad.models import get_config
    from test_train import TINY_MODEL

    tiny = tmp_path / "tiny.json"
    tiny.write_text(get_config("student", **TINY_MODEL).to_json())
    run = tmp_path / "run"
    assert main(["train", "--data-root", str(tiny_root), "--config", str(tiny), "--iters", "1", "--batch-size", "2",
                 "--val-every", "0", "--no-progress", "--out", str(run)]) == 0
    ids = {}
    for name, seed in (("a", "0"), ("b", "0"), ("c", "1")):
        out = tmp_path / f"{name}.json"
        assert main(["predict", "--run", str(run), "--data-root", str(tiny_root), "--split", "val_unseen",
                     "--sample", "2", "--seed", seed, "--out", str(out)]) == 0
        ids[name] = [r["instr_id"] for r in json.loads(out.read_text())]
    every = {f"{path}_{k}" for path in (5, 6, 7) for k in range(3)}       # val_unseen: 3 paths x 3 instructions
    assert len(set(ids["a"])) == 2 and ids["a"] == ids["b"] and set(ids["a"]) | set(ids["c"]) <= every
    assert ids["a"] != ids["c"]                                             # another seed, another draw
    assert main(["evaluate", "--data-root", str(tiny_root), "--split", "val_unseen", "--only-present",
                 "--preds", str(tmp_path / "a.json")]) == 0
    assert "2 episodes" in capsys.readouterr().out
    assert main(["predict", "--run", str(run), "--data-root", str(tiny_root), "--split", "val_unseen",
                 "--sample", "10", "--out", str(tmp_path / "d.json")]) == 2
    assert not (tmp_path / "d.json").exists()
