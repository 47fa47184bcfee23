"""``qad demo``: the whole pipeline on the built-in world, on a laptop CPU, in minutes: build the world, train a
small teacher, distil a small student, evaluate both beside a random walk, measure, report. Each step reuses a
finished run (``qad.pipeline``'s stages), so a second run reuses what the first built."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from .paths import atomic_write_text
from .pipeline import _log, distill_stage, evaluate_baseline, evaluate_run, stage_config, train_stage
from .train.config import train_options


def query_pairs(teacher_run: Path, student_run: Path, data, split: str, n_episodes: int = 8) -> dict:
    """Teacher and student navigable queries at the first step of the student's greedy rollout on the same
    states: ``{"local": (T [K,d], S [K,d]), "global": ...}`` (student queries through its NTD projection)."""
    from .agent.rollout import rollout
    from .env import NavEnv
    from .train.distill import load_query_projection
    from .train.runs import load_run_model

    teacher, student = load_run_model(teacher_run), load_run_model(student_run)
    projection = load_query_projection(student_run)
    env = NavEnv(data.graphs, data.features, max_steps=15, objects=data.objects)
    with torch.no_grad():
        res = rollout(student, env, data.splits[split][:n_episodes], data.tokenizer, "argmax", followers=[teacher])
        step = res.steps[0]
        out = {}
        for branch in ("local", "global"):
            t, s = getattr(step.follower_outputs[0], f"q_{branch}"), getattr(step.outputs, f"q_{branch}")
            if t is None or s is None:
                continue
            if projection is not None:
                s = projection(s)
            if t.shape == s.shape:
                out[branch] = (t[0].numpy(), s[0].numpy())
    return out


def run(out: str | Path, iters: int = 60, distill_iters: int = 60, seed: int = 0, log=_log,
             data_root: str | Path | None = None) -> Path:
    """Build the world (or use ``data_root``), train a small teacher, distil a small student, evaluate,
    measure, report."""
    from .data.world import default_world_root
    from .eval.efficiency import benchmark
    from .models import NavigatorConfig
    from .train.data import load_data
    from .viz import Section, write_report
    from .viz.charts import plot_curves, plot_tradeoff
    from .viz.queries import plot_query_pca, plot_query_similarity
    from .viz.trajectory import plot_trajectory

    out = Path(out).resolve()   # the report links its pictures relative to this folder
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    root = Path(data_root) if data_root else default_world_root()
    log(f"[demo] {'data root' if data_root else 'built-in world'}: {root}")
    fields = dict(seed=seed, val_max_episodes=40, batch_size=16)
    teacher = train_stage(out / "teacher", log, "teacher-small",
                          stage_config("demo-teacher", iters=iters, val_every=max(1, iters // 2), **fields),
                          data_root=str(root))
    student_options = train_options("demo-student")   # recorded in distill_config.json
    student_fields = dict(val_every=max(1, distill_iters // 2), **fields)
    student = distill_stage(out / "student", teacher, log, "student-small",
                            stage_config(student_options, iters=distill_iters, **student_fields),
                            stage_config(student_options, iters=max(1, distill_iters // 6), **student_fields),
                            student_options, data_root=str(root))
    log("[demo] evaluating on val_unseen")
    data = load_data(root, "r2r", ["val_unseen"])
    evals = [evaluate_run(teacher, data, "val_unseen", 15), evaluate_run(student / "best", data, "val_unseen", 15),
             evaluate_baseline("random", data, "val_unseen", seed)]
    evals[1].name = "student"
    log("[demo] measuring efficiency")
    configs = {"teacher": NavigatorConfig.from_json_file(teacher / "best" / "config.json"),
               "student": NavigatorConfig.from_json_file(student / "best" / "config.json")}
    eff = benchmark(list(configs), threads=torch.get_num_threads(), repeats=20, warmup=5, configs=configs)
    results = {"models": eff["models"], "results": {e.name: e.summary for e in evals}, "protocol": eff["protocol"]}
    atomic_write_text(out / "results.json", json.dumps(results, indent=1))

    figs = out / "figures"
    ep = data.splits["val_unseen"][0]
    paths = {e.name: [t[0] for t in p["trajectory"]] for e in evals[:2]
             for p in e.predictions if p["instr_id"] == ep.instr_id}
    pictures = {
        "trajectory": plot_trajectory(data.graphs[ep.scan], paths, figs / "trajectory.png", reference=ep.path,
                                      instruction=ep.instruction, goals=ep.goals, title=ep.instr_id),
        "curves_teacher": plot_curves(teacher / "log.jsonl", figs / "curves_teacher.png"),
        "curves_student": plot_curves(student / "finetune" / "log.jsonl", figs / "curves_student.png"),
    }
    rows = [{"name": e.name, "sr": e.summary["sr"], "gflops": eff["models"][e.name]["gflops"],
             "params": eff["models"][e.name]["params"]} for e in evals if e.name in eff["models"]]
    pictures["tradeoff"] = plot_tradeoff(rows, figs / "tradeoff.png")
    pairs = query_pairs(teacher, student / "best", data, "val_unseen")
    if pairs:
        t = {k: v[0] for k, v in pairs.items()}
        s = {k: v[1] for k, v in pairs.items()}
        pictures["query_similarity"] = plot_query_similarity(t, s, figs / "query_similarity.png")
        pictures["query_pca"] = plot_query_pca(t, s, figs / "query_pca.png")
    table = [{"model": e.name, **{k: round(e.summary.get(k, float("nan")), 2) for k in ("sr", "spl", "osr", "ne", "tl")},
              "params_M": round(eff["models"][e.name]["params"] / 1e6, 2) if e.name in eff["models"] else "",
              "gflops": round(eff["models"][e.name]["gflops"], 2) if e.name in eff["models"] else "",
              "steps_per_s": round(eff["models"][e.name]["steps_per_s"], 1) if e.name in eff["models"] else ""}
             for e in evals]
    sections = [
        Section("What ran", f"The built-in world ({root}), a `teacher-small` QAD teacher trained {iters} iterations "
                f"(teacher forcing), a `student-small` distilled from it in two stages (NTD in pretraining, "
                f"NTD + policy KL in fine-tuning, {distill_iters} iterations), both evaluated greedily on "
                f"val_unseen beside a random walk. Total time {time.time() - t0:.0f} s. A demo budget: see "
                "docs/results.md for trained-to-convergence numbers."),
        Section("Results (val_unseen)", "SR/SPL/OSR in %, NE/TL in metres; Params, GFLOPs (batch 8, thop) and "
                "steps/s (batch 1, FP32) from `qad bench efficiency`'s protocol.", tables=[table]),
        Section("A trajectory", "Teacher and student on the first val_unseen episode; the green band is the "
                "reference path.", images=[pictures["trajectory"]]),
        Section("Accuracy vs cost", "", images=[pictures["tradeoff"]]),
        Section("Training curves", "", images=[pictures["curves_teacher"], pictures["curves_student"]]),
    ]
    if "query_similarity" in pictures:
        sections.append(Section("Query alignment", "Cosine similarity of the teacher's and the student's navigable "
                                "queries at the first step (diagonal = same slot), and their PCA.",
                                images=[pictures["query_similarity"], pictures["query_pca"]]))
    from .viz.episode import episode_pages   # the shown episode, step by step (episodes/<id>.html)
    sections.append(episode_pages(out, teacher, data, "val_unseen", [ep], student_run=student / "best"))
    md, html = write_report(out, "qad demo", sections)
    log(f"[demo] done in {time.time() - t0:.0f} s: {md} and {html}")
    return out
