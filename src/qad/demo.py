"""``qad demo``: the whole pipeline on the built-in world, on a laptop CPU, in minutes: build the world, train a
small teacher, distil a small student, evaluate both beside a random walk, measure, report. Each step reuses a
finished run (``qad.pipeline``'s stages), so a second run reuses what the first built."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch

from .paths import atomic_write_text
from .pipeline import (
    IterationClock,
    Stages,
    TimeBar,
    distill_stage,
    evaluate_baseline,
    evaluate_run,
    say_time,
    stage_config,
    stage_done,
    train_stage,
)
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


STAGES = ["world", "teacher", "student", "evaluation", "efficiency", "report"]


def _say(msg: str) -> None:
    """A stage line on stdout, clear of any progress bar on stderr."""
    from tqdm import tqdm

    tqdm.write(msg, file=sys.stdout)
    sys.stdout.flush()


def _bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, dynamic_ncols=True, leave=False)


def run(
    out: str | Path,
    iters: int = 60,
    distill_iters: int = 60,
    seed: int = 0,
    log=_say,
    data_root: str | Path | None = None,
    progress: bool | None = None,
) -> Path:
    """Build the world (or use ``data_root``), train a small teacher, distil a small student, evaluate,
    measure, report. ``log``: the stage lines and the closing summary; ``progress``: progress bars on stderr
    (None: when stderr is a terminal)."""
    from .data.world import default_world_root
    from .data.world.build import MANIFEST, WORLD_VERSION
    from .eval.efficiency import benchmark
    from .models import NavigatorConfig
    from .paths import cache_dir
    from .train.data import load_data
    from .viz import Section, write_report
    from .viz.charts import plot_curves, plot_tradeoff
    from .viz.queries import plot_query_pca, plot_query_similarity
    from .viz.trajectory import plot_trajectory

    if progress is None:
        progress = sys.stderr.isatty()
    quiet = lambda msg: None  # noqa: E731  (the stage lines say it)
    stages = Stages(STAGES, log)
    out = Path(out).resolve()  # the report links its pictures relative to this folder
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    if data_root:
        root = Path(data_root)
        stages.reused("world", f"data root {root}, given")
    elif (cache_dir() / "world" / f"small-seed0-v{WORLD_VERSION}" / MANIFEST).exists():
        root = default_world_root()
        stages.reused("world", f"built-in world {root}, reused")
    else:  # docs/results.md: the full world (about 10x the small one's houses) builds in 45 s with features
        stages.start("world", "building the built-in world (size small, once)", 30, "from its size")
        root = default_world_root()
        stages.done()
    fields: dict[str, Any] = dict(seed=seed, val_max_episodes=40, batch_size=16)
    teacher_cfg = stage_config("demo-teacher", iters=iters, val_every=max(1, iters // 2), **fields)
    teacher = out / "teacher"
    if stage_done(teacher):
        stages.reused("teacher")
    else:
        word = "resuming" if (teacher / "last").exists() else "training"
        stages.start("teacher", f"{word} teacher-small for {iters} iterations")
        clock = IterationClock([(teacher, iters)], stages.estimate, teacher_cfg.time_budget_s)
        try:
            train_stage(teacher, quiet, "teacher-small", teacher_cfg, data_root=str(root), progress=progress)
        finally:
            clock.stop()
        stages.done()
    student_options = train_options("demo-student")  # recorded in distill_config.json
    student_fields: dict[str, Any] = dict(val_every=max(1, distill_iters // 2), **fields)
    student_cfg = stage_config(student_options, iters=distill_iters, **student_fields)
    pretrain_cfg = stage_config(student_options, iters=max(1, distill_iters // 6), **student_fields)
    student = out / "student"
    if (student / "best").exists() and stage_done(student / "finetune"):
        stages.reused("student")
    else:
        word = "resuming" if (student / "finetune").exists() else "distilling"
        stages.start(
            "student", f"{word} the teacher into student-small for {pretrain_cfg.iters} + {distill_iters} iterations"
        )
        parts = [(student / "finetune", distill_iters)]
        if not stage_done(student / "pretrain"):
            parts.insert(0, (student / "pretrain", pretrain_cfg.iters))
        clock = IterationClock(parts, stages.estimate)
        try:
            distill_stage(
                student,
                teacher,
                quiet,
                "student-small",
                student_cfg,
                pretrain_cfg,
                student_options,
                data_root=str(root),
                progress=progress,
            )
        finally:
            clock.stop()
        stages.done()
    data = load_data(root, "r2r", ["val_unseen"])
    n = len(data.splits["val_unseen"])
    stages.start("evaluation", f"teacher, student and a random walk on val_unseen, {n} episodes each")
    bar = _bar(2 * n, "evaluate", progress)
    paces = {}

    def evaluate(run: Path, name: str, left: int):
        t = time.time()
        ev = evaluate_run(run, data, "val_unseen", 15, bar=bar or _Counted(), batch_size=16)
        took = time.time() - t
        stages.estimate(stages.elapsed() + left * took / n, f"{took / n:.2f} s an episode for the {name}")
        batch_steps = sum(
            max(len(p["trajectory"]) for p in ev.predictions[i : i + 16]) - 1 for i in range(0, len(ev.predictions), 16)
        )
        paces[name] = took / max(1, batch_steps)  # seconds a step of a batch of 16
        return ev

    try:
        evals = [
            evaluate(teacher, "teacher", n),
            evaluate(student / "best", "student", 0),
            evaluate_baseline("random", data, "val_unseen", seed),
        ]
    finally:
        if bar is not None:
            bar.close()
    evals[1].name = "student"
    stages.done()
    configs = {
        "teacher": NavigatorConfig.from_json_file(teacher / "best" / "config.json"),
        "student": NavigatorConfig.from_json_file(student / "best" / "config.json"),
    }
    repeats, warmup = 20, 5
    steps = warmup + repeats + math.ceil(repeats / 5) + 2  # untimed, timed, a round's untimed, GFLOPs
    guess = steps * sum(paces.values()) / 10  # a batch-16 step of the evaluation: some 10 of batch 1
    stages.start(
        "efficiency",
        f"Params, GFLOPs and steps/s of both ({warmup} + {repeats} steps each)",
        guess,
        "from the evaluation's pace",
    )
    timer = TimeBar(guess, "efficiency", progress)
    try:
        eff = benchmark(list(configs), threads=torch.get_num_threads(), repeats=repeats, warmup=warmup, configs=configs)
    finally:
        timer.close()
    stages.done()
    stages.start("report", "figures, episode pages, report.md and report.html", 10, "a few pictures")
    results = {"models": eff["models"], "results": {e.name: e.summary for e in evals}, "protocol": eff["protocol"]}
    atomic_write_text(out / "results.json", json.dumps(results, indent=1))

    figs = out / "figures"
    ep = data.splits["val_unseen"][0]
    paths = {
        e.name: [t[0] for t in p["trajectory"]]
        for e in evals[:2]
        for p in e.predictions
        if p["instr_id"] == ep.instr_id
    }
    pictures = {
        "trajectory": plot_trajectory(
            data.graphs[ep.scan],
            paths,
            figs / "trajectory.png",
            reference=ep.path,
            instruction=ep.instruction,
            goals=ep.goals,
            title=ep.instr_id,
        ),
        "curves_teacher": plot_curves(teacher / "log.jsonl", figs / "curves_teacher.png"),
        "curves_student": plot_curves(student / "finetune" / "log.jsonl", figs / "curves_student.png"),
    }
    rows = [
        {
            "name": e.name,
            "sr": e.summary["sr"],
            "gflops": eff["models"][e.name]["gflops"],
            "params": eff["models"][e.name]["params"],
        }
        for e in evals
        if e.name in eff["models"]
    ]
    pictures["tradeoff"] = plot_tradeoff(rows, figs / "tradeoff.png")
    pairs = query_pairs(teacher, student / "best", data, "val_unseen")
    if pairs:
        t = {k: v[0] for k, v in pairs.items()}
        s = {k: v[1] for k, v in pairs.items()}
        pictures["query_similarity"] = plot_query_similarity(t, s, figs / "query_similarity.png")
        pictures["query_pca"] = plot_query_pca(t, s, figs / "query_pca.png")
    table = [
        {
            "model": e.name,
            **{k: round(e.summary.get(k, float("nan")), 2) for k in ("sr", "spl", "osr", "ne", "tl")},
            "params_M": round(eff["models"][e.name]["params"] / 1e6, 2) if e.name in eff["models"] else "",
            "gflops": round(eff["models"][e.name]["gflops"], 2) if e.name in eff["models"] else "",
            "steps_per_s": round(eff["models"][e.name]["steps_per_s"], 1) if e.name in eff["models"] else "",
        }
        for e in evals
    ]
    sections = [
        Section(
            "What ran",
            f"The built-in world ({root}), a `teacher-small` QAD teacher trained {iters} iterations "
            f"(teacher forcing), a `student-small` distilled from it in two stages (NTD in pretraining, "
            f"NTD + policy KL in fine-tuning, {distill_iters} iterations), both evaluated greedily on "
            f"val_unseen beside a random walk. Total time {time.time() - t0:.0f} s. A demo budget: see "
            "docs/results.md for trained-to-convergence numbers.",
        ),
        Section(
            "Results (val_unseen)",
            "SR/SPL/OSR in %, NE/TL in metres; Params, GFLOPs (batch 8, thop) and "
            "steps/s (batch 1, FP32) from `qad bench efficiency`'s protocol.",
            tables=[table],
        ),
        Section(
            "A trajectory",
            "Teacher and student on the first val_unseen episode; the green band is the reference path.",
            images=[pictures["trajectory"]],
        ),
        Section("Accuracy vs cost", "", images=[pictures["tradeoff"]]),
        Section("Training curves", "", images=[pictures["curves_teacher"], pictures["curves_student"]]),
    ]
    if "query_similarity" in pictures:
        sections.append(
            Section(
                "Query alignment",
                "Cosine similarity of the teacher's and the student's navigable "
                "queries at the first step (diagonal = same slot), and their PCA.",
                images=[pictures["query_similarity"], pictures["query_pca"]],
            )
        )
    from .viz.episode import episode_pages  # the shown episode, step by step (episodes/<id>.html)

    sections.append(episode_pages(out, teacher, data, "val_unseen", [ep], student_run=student / "best"))
    md, html = write_report(out, "qad demo", sections)
    stages.done()
    summary(log, out, Path(md), Path(html), results, time.time() - t0)
    return out


class _Counted:
    """A bar that only counts (``evaluate_run`` then goes batch by batch, as with a bar)."""

    def update(self, n: int) -> None:
        pass


def summary(log, out: Path, md: Path, html: Path, results: dict, seconds: float) -> None:
    """What to open, and the headline numbers."""
    sr = results["results"]
    models = results["models"]
    log(f"[demo] done in {say_time(seconds)}. Open:")
    log(f"  report    {html}  (also {md.name})")
    pages = sorted((out / "episodes").glob("*.html"))
    if pages:
        log(f"  episodes  {pages[0]}" + (f"  (+{len(pages) - 1} more)" if len(pages) > 1 else ""))
    log(f"  results   {out / 'results.json'}")
    log(f"  runs      {out / 'teacher'}  {out / 'student'}")
    line = "  val_unseen SR: " + ", ".join(
        f"{k} {sr[k]['sr']:.1f}" for k in ("teacher", "student", "random") if k in sr and "sr" in sr[k]
    )
    log(line)
    if {"teacher", "student"} <= set(models):
        t, s = models["teacher"], models["student"]
        log(
            f"  student: {100 * s['params'] / t['params']:.0f}% of the teacher's parameters, "
            f"{s['steps_per_s'] / t['steps_per_s']:.1f}x its steps/s (batch 1)"
        )
