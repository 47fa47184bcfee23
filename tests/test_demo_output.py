"""What ``qad demo`` prints: a line as each stage starts (with an estimate) and ends (with its time), "reused"
for the stages a second run reuses, and a closing summary naming files that exist."""

import re
import statistics
from pathlib import Path

import pytest

from qad.demo import STAGES


def _stage_lines(text: str) -> list[tuple[int, str, str]]:
    return [(int(m[1]), m[2], m[3]) for m in re.finditer(r"^\[(\d)/7\] (\w+): (.*)$", text, re.M)]


@pytest.mark.slow
def test_demo_prints_its_stages_estimates_times_and_what_to_open(tiny_root, tmp_path, capsys):
    from qad.cli import main

    out = tmp_path / "demo"
    argv = ["demo", "--data-root", str(tiny_root), "--iters", "2", "--distill-iters", "2", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    first = capsys.readouterr()
    lines = _stage_lines(first.out)
    assert [name for _, name, _ in lines] == ["world"] + [s for s in STAGES[1:] for _ in (0, 1)]
    assert [i for i, _, _ in lines] == [1] + [i for i in range(2, 8) for _ in (0, 1)]
    assert lines[0][2].endswith("given (0 s)")
    for (_, name, begun), (_, same, ended) in zip(lines[1::2], lines[2::2]):
        assert name == same
        assert re.search(r"\(about \d+ (s|min)\b", begun), begun            # an estimate as it starts
        assert re.fullmatch(r"done in \d+ (s|min \d+ s|min)", ended), ended   # its time as it ends
    assert "training demo-teacher for 2 iterations" in lines[1][2]
    assert "1 + 2 iterations" in lines[3][2]
    from qad.demo import DISTILL_ITERS, DISTILL_PRETRAIN_ITERS, UNDISTILLED_ITERS

    alone = round(3 * UNDISTILLED_ITERS / (DISTILL_PRETRAIN_ITERS + DISTILL_ITERS))  # the shipped ratio, to 1 + 2
    assert f"without the teacher for {alone} iterations" in lines[5][2]
    assert "on val_unseen, 9 episodes in 1 house" in lines[7][2]
    assert "\r" not in first.err                                   # --no-progress: no bar
    summary = first.out[first.out.index("[demo] done in"):]
    named = [Path(p) for p in re.findall(r"(?<!\S)(/\S+)", summary)]
    assert {p.name for p in named} >= {"report.html", "results.json", "preds"}
    assert any(p.parent.name == "episodes" and p.suffix == ".html" for p in named)
    assert all(p.exists() for p in named), [p for p in named if not p.exists()]
    assert "report.md" in summary and (out / "report.md").exists()
    sr = re.search(r"val_unseen SR \(9 episodes\): teacher ([\d.]+), student ([\d.]+), "
                   r"student-alone ([\d.]+), random ([\d.]+)", summary)
    import json

    results = json.loads((out / "results.json").read_text())
    assert [float(x) for x in sr.groups()] == [round(results["results"][k]["sr"], 1)
                                               for k in ("teacher", "student", "student-alone", "random")]
    gain = results["comparisons"]["student - student-alone"]["sr"]
    said = re.search(r"distilled minus alone: ([-+][\d.]+) SR \(95% interval \[([-+][\d.]+), ([-+][\d.]+)\]", summary)
    assert [float(x) for x in said.groups()] == [round(gain[k], 2) for k in ("diff", "lo", "hi")]
    assert gain["lo"] <= gain["diff"] <= gain["hi"] and results["comparisons"]["student - teacher"]["num_episodes"] == 9
    targets = re.findall(r"^  (met|NOT met): (.*): (.*)$", summary, re.M)
    assert len(targets) == 5 and [t[0] == "met" for t in targets] == [r["met"] for r in results["targets"]]
    models = results["models"]
    share = re.search(r"without the word table\): ([\d.]+)%", summary)
    params = {name: models[name]["params_no_embed"] for name in ("student", "teacher")}
    assert float(share[1]) == round(100 * params["student"] / params["teacher"], 1)
    one, episode = results["models_1_thread"], results["rollout_speed"]["ratio"]
    speed = re.search(r"one thread\): ([\d.]+)x \(spread ([\d.]+)% over 3 passes\); the benchmark step: "
                      r"([\d.]+)x at one thread", summary)
    assert float(speed[1]) == round(episode["median"], 1) and float(speed[2]) == round(100 * episode["spread"], 1)
    assert float(speed[3]) == round(one["student"]["steps_per_s"] / one["teacher"]["steps_per_s"], 1)
    passes = {r["model"]: r["steps_per_s_repeats"] for r in results["rollout_speed"]["rows"]}   # real episodes
    assert episode["repeats"] == pytest.approx([s / t for s, t in zip(passes["student"], passes["teacher"])])
    assert len(episode["repeats"]) == 3 and episode["median"] == statistics.median(episode["repeats"])

    # the predictions re-scored and re-rolled apart from the demo: the same SR, the same route per episode
    from qad.eval.evaluator import evaluate, load_predictions
    from qad.eval.rollouts import evaluate_split
    from qad.train.data import load_data
    from qad.train.runs import load_run_model

    data = load_data(tiny_root, "r2r", ["val_unseen"])
    episodes = data.splits["val_unseen"]
    for name, run in (("teacher", out / "teacher"), ("student", out / "student" / "best"),
                      ("student-alone", out / "student-alone")):
        written = load_predictions(out / "preds" / f"{name}.json")
        assert evaluate(data.graphs, episodes, written)["summary"]["sr"] == results["results"][name]["sr"]
        _, _, again = evaluate_split(load_run_model(run), data, "val_unseen", batch_size=2, max_steps=15)
        assert {p["instr_id"]: p["trajectory"] for p in again} == {
            i: [list(t) for t in p.trajectory] for i, p in written.items()}, name

    assert main(argv) == 0                                         # the second run reuses the three runs
    lines = _stage_lines(capsys.readouterr().out)
    assert [(name, text) for _, name, text in lines[:4]] == [
        ("world", lines[0][2]), ("teacher", "reused (0 s)"), ("student", "reused (0 s)"),
        ("undistilled", "reused (0 s)")]
    assert [name for _, name, _ in lines[4:]] == [s for s in STAGES[4:] for _ in (0, 1)]


def test_demo_refuses_training_flags_and_changed_weights_before_any_work(tmp_path, capsys):
    import shutil

    from qad import shipped
    from qad.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--iters", "5", "--out", str(out)]) == 2
    assert "add --from-scratch" in capsys.readouterr().err
    weights = tmp_path / "weights"
    shutil.copytree(shipped.SHIPPED, weights)
    config = weights / "student" / "config.json"
    config.write_text(config.read_text().replace('"hidden_size": 64', '"hidden_size": 65'))
    assert main(["demo", "--weights", str(weights), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "student/config.json: sha256" in err[0] and "--from-scratch" in err[0]
    assert not out.exists()


@pytest.mark.slow
def test_demo_from_the_shipped_weights_trains_nothing_and_reports_what_they_score(tmp_path, capsys):
    import json

    from qad import shipped
    from qad.cli import main
    from qad.eval.evaluator import evaluate
    from qad.train.data import load_data

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    lines = [(name, line) for _, name, line in _stage_lines(text) if name in ("teacher", "student", "undistilled")]
    assert [name for name, _ in lines] == ["teacher", "student", "undistilled"]    # one line each: nothing trains
    for name, line in lines:
        assert re.fullmatch(r"shipped weights \(demo-(teacher|student), \d+ iterations, trained in .*\), "
                            r"sha256 checked \(0 s\)", line), (name, line)
    assert not any((out / name).exists() for name in ("teacher", "student", "student-alone"))   # nothing trained
    results = json.loads((out / "results.json").read_text())
    data = load_data(shipped.demo_world_root(), "r2r", ["test"])           # built by the demo, in this test's cache
    episodes = data.splits["test"]
    assert results["split"] == "test" and results["num_episodes"] == len(episodes) >= 1500
    assert len({ep.scan for ep in episodes}) >= 8
    for name in ("teacher", "student", "student-alone", "random"):
        scored = evaluate(data.graphs, episodes, out / "preds" / f"{name}.json")["summary"]
        assert scored["sr"] == pytest.approx(results["results"][name]["sr"], abs=1e-9), name
        assert scored["num_episodes"] == len(episodes)
    gain = results["comparisons"]["student - student-alone"]["sr"]
    sr = {name: results["results"][name]["sr"] for name in ("student", "student-alone")}
    assert gain["diff"] == pytest.approx(sr["student"] - sr["student-alone"])
    assert [r["target"] for r in results["targets"]][0].startswith("teacher SR >= the student alone's + 8")
    report = (out / "report.md").read_text()
    assert report.index("Distillation against training alone") < report.index("Targets")   # the report leads with it
    assert (out / "figures" / "learning_curves.png").exists()
