"""``qad demo``: the whole pipeline on the built-in world, on a laptop CPU, in minutes: build the world, train a
small teacher, distil a small student, evaluate both beside a random walk, measure, report. Each step reuses a
finished run (``qad.pipeline``'s stages), so a second run reuses what the first built."""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from . import shipped
from .errors import ConfigError
from .paths import atomic_write_text
from .pipeline import (
    IterationClock,
    Stages,
    TimeBar,
    distill_stage,
    evaluate_baseline,
    evaluate_run,
    same_run,
    say_time,
    stage_config,
    stage_done,
    train_stage,
)
from .train.config import train_options


def query_pairs(teacher_run: Path, student_run: Path, data, split: str, n_episodes: int = 8) -> dict:
    """Teacher and student navigable queries at the first step of the student's greedy rollout on the same
    states: ``{"local": (T [K,d], S [K,d]), "global": ...}`` (student queries through its NTD projection)."""
    from .agent.envs import env_for
    from .agent.rollout import rollout
    from .train.distill import load_query_projection
    from .train.runs import load_run_model

    teacher, student = load_run_model(teacher_run), load_run_model(student_run)
    projection = load_query_projection(student_run)
    env = env_for(data, 15, student, teacher)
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


STAGES = ["world", "teacher", "student", "undistilled", "evaluation", "efficiency", "report"]

# The from-scratch recipe: what the shipped weights were trained with (qad/demo_weights/MANIFEST.json; a test
# keeps the two the same). Iterations at batch 16, each model to its plateau (docs/results.md, the full world): the
# teacher 2250 (a 105-minute fitted schedule to 750, then continued with --init to its plateau rule), the distilled
# student 100 + 2800 (stopped by --patience 4, best/ at 100 + 1200), the student alone 4110 (best/ at 2400).
TEACHER_ITERS, DISTILL_PRETRAIN_ITERS, DISTILL_ITERS, UNDISTILLED_ITERS = 2250, 100, 2800, 4110
BATCH, VAL_EPISODES = 16, 200
VAL_EVERY = {"teacher": 150, "student": 400, "undistilled": 400}  # iterations between validations
# The built-in world's test split: 2112 episodes in 8 houses that no model trained on and no validation chose a
# checkpoint on; enough to tell a 3-SR difference (a --data-root demo evaluates on its val_unseen).
EVAL_SPLIT, EVAL_BATCH = "test", 32
SLOT_EPISODES = 64  # episodes whose decisions measure the slots' diversity
SPEED_EPISODES, SPEED_REPEATS = 20, 3  # the speed target: real episodes (qad bench rollout), interleaved passes
PATIENCE = 3  # validations without gain after the best that make a plateau (the curves' stars)
TARGETS = {
    "teacher_lead": 8.0,
    "student_sr_share": 0.9,
    "distill_gain": 3.0,
    "student_params_share": 0.1,
    "student_speedup": 5.0,
}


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


@dataclass
class Models:
    """Where the demo's three models are: checkpoint (or run) folders, their training logs, and what made them."""

    checkpoints: dict[str, Path]
    logs: dict[str, Path]
    runs: dict[str, Path]  # the run folders their learning curves are read from (qad.train.curves)
    made: str  # one sentence for the report


def run(
    out: str | Path,
    iters: int | None = None,
    distill_iters: int | None = None,
    seed: int = 0,
    log=_say,
    data_root: str | Path | None = None,
    progress: bool | None = None,
    from_scratch: bool = False,
    weights: str | Path | None = None,
) -> Path:
    """The built-in world (or ``data_root``), a teacher, the student distilled from it and the same student
    trained without it: the shipped weights (``weights``, default ``qad/demo_weights``), or, with
    ``from_scratch`` (implied by ``data_root``), trained here for ``iters`` (teacher) and ``distill_iters``
    (student fine-tuning) iterations; all three evaluated live on val_unseen beside a random walk, measured,
    reported. ``log``: the stage lines and the closing summary; ``progress``: bars on stderr (None: when stderr is a
    terminal)."""
    from .data.world.build import MANIFEST
    from .paths import cache_dir

    if progress is None:
        progress = sys.stderr.isatty()
    if data_root is not None:
        from_scratch = True  # the shipped weights are the built-in world's
    if not from_scratch and (iters is not None or distill_iters is not None):
        raise ConfigError("--iters and --distill-iters set the training of --from-scratch: add --from-scratch")
    t0 = time.time()
    weights = Path(weights) if weights else shipped.SHIPPED
    manifest = None if from_scratch else shipped.check(weights)
    stages = Stages(STAGES, log)
    from .train.rundir import check_out_dir, check_out_kind

    check_out_kind(out, "demo")  # never over a folder of the user's or a run of another kind
    out = check_out_dir(Path(out).resolve())  # the report links its pictures relative to this folder
    if data_root:
        root = Path(data_root)
        stages.reused("world", f"data root {root}, given")
    elif (cache_dir() / "world" / shipped.world_name() / MANIFEST).exists():
        root = shipped.demo_world_root()
        stages.reused("world", f"built-in world {root}, reused")
    else:
        stages.start("world", f"building the built-in world {shipped.world_name()} (once)", 240, "from its size")
        root = shipped.demo_world_root()
        stages.done()
    if manifest is not None:
        models = _shipped(weights, manifest, stages)
    else:
        models = _train(out, root, stages, iters or TEACHER_ITERS, distill_iters or DISTILL_ITERS, seed, progress)
    split = "val_unseen" if data_root is not None else EVAL_SPLIT
    _evaluate_and_report(out, root, models, stages, seed, progress, log, t0, split)
    return out


def _shipped(root: Path, manifest: dict, stages: Stages) -> Models:
    names = {"teacher": "teacher", "student": "student", "undistilled": "student-alone"}
    for stage, name in names.items():
        m = manifest["models"][name]
        stages.reused(
            stage,
            f"shipped weights ({m['preset'] or name}, {m['iterations']} iterations, trained in "
            f"{say_time(m['train_seconds'])}), sha256 checked",
        )
    return Models(
        checkpoints={name: root / name for name in names.values()},
        logs={name: root / name / "log.jsonl" for name in names.values()},
        runs={name: root / name for name in names.values()},
        made=f"shipped weights ({root}), trained by the commands in its MANIFEST.json on {manifest['machine']}",
    )


def _train(out: Path, root: Path, stages: Stages, iters: int, distill_iters: int, seed: int, progress) -> Models:
    quiet = lambda msg: None  # noqa: E731  (the stage lines say it)
    fields: dict[str, Any] = dict(seed=seed, val_max_episodes=VAL_EPISODES, batch_size=BATCH)
    pretrain_iters = max(1, round(distill_iters * DISTILL_PRETRAIN_ITERS / DISTILL_ITERS))
    alone_iters = max(
        1, round((pretrain_iters + distill_iters) * UNDISTILLED_ITERS / (DISTILL_PRETRAIN_ITERS + DISTILL_ITERS))
    )
    teacher, student, alone = out / "teacher", out / "student", out / "student-alone"

    def train_one(stage: str, run: Path, preset: str, n: int, what: str) -> None:
        cfg = stage_config(preset, iters=n, val_every=max(1, min(VAL_EVERY[stage], n)), **fields)
        same_run(run, cfg)  # a run of other iterations there is refused, never reused as this one
        if stage_done(run):
            return stages.reused(stage)
        stages.start(stage, f"{'resuming' if (run / 'last').exists() else 'training'} {what} for {n} iterations")
        clock = IterationClock([(run, n)], stages.estimate, cfg.time_budget_s)
        try:
            train_stage(run, quiet, preset, cfg, data_root=str(root), progress=progress)
        finally:
            clock.stop()
        stages.done()

    train_one("teacher", teacher, "demo-teacher", iters, "demo-teacher")
    student_options = train_options("demo-student")  # recorded in distill_config.json
    student_fields: dict[str, Any] = dict(val_every=max(1, min(VAL_EVERY["student"], distill_iters)), **fields)
    student_cfg = stage_config(student_options, iters=distill_iters, **student_fields)
    pretrain_cfg = stage_config(student_options, iters=pretrain_iters, **student_fields)
    same_run(student / "finetune", student_cfg)
    same_run(student / "pretrain", pretrain_cfg)
    if (student / "best").exists() and stage_done(student / "finetune"):
        stages.reused("student")
    else:
        word = "resuming" if (student / "finetune").exists() else "distilling"
        stages.start(
            "student", f"{word} the teacher into demo-student for {pretrain_iters} + {distill_iters} iterations"
        )
        parts = [(student / "finetune", distill_iters)]
        if not stage_done(student / "pretrain"):
            parts.insert(0, (student / "pretrain", pretrain_iters))
        clock = IterationClock(parts, stages.estimate)
        try:
            distill_stage(
                student,
                teacher,
                quiet,
                "demo-student",
                student_cfg,
                pretrain_cfg,
                student_options,
                data_root=str(root),
                progress=progress,
            )
        finally:
            clock.stop()
        stages.done()
    train_one("undistilled", alone, "demo-student", alone_iters, "demo-student without the teacher")
    return Models(
        checkpoints={"teacher": teacher, "student": student / "best", "student-alone": alone},
        logs={
            "teacher": teacher / "log.jsonl",
            "student": student / "finetune" / "log.jsonl",
            "student-alone": alone / "log.jsonl",
        },
        runs={"teacher": teacher, "student": student, "student-alone": alone},
        made=f"trained here from scratch (teacher {iters} iterations, student {pretrain_iters} + {distill_iters}, "
        f"undistilled student {alone_iters}, batch {BATCH})",
    )


def targets(results: dict) -> list[dict]:
    """The demo's targets against the measured numbers: ``[{target, measured, met}]``. Each SR comparison is
    paired over the same episodes (``results["comparisons"]``: the difference and its 95% interval)."""
    sr = {k: v["sr"] for k, v in results["results"].items() if "sr" in v}
    pairs = results["comparisons"]
    models = results["models"]
    t, s = models["teacher"], models["student"]
    one_t, one_s = results["models_1_thread"]["teacher"], results["models_1_thread"]["student"]
    rows = []

    def add(target: str, value: float, goal: float, text: str, at_most: bool = False) -> None:
        rows.append({"target": target, "measured": text, "met": bool(value <= goal if at_most else value >= goal)})

    def interval(name: str) -> str:
        d = pairs[name]
        return f"{d['diff']:+.2f} [{d['lo']:+.2f}, {d['hi']:+.2f}]"

    lead = pairs["teacher - student-alone"]["diff"]
    add(
        f"teacher SR >= the student alone's + {TARGETS['teacher_lead']:g}",
        lead,
        TARGETS["teacher_lead"],
        interval("teacher - student-alone"),
    )
    share = sr["student"] / max(sr["teacher"], 1e-9)
    add("distilled student SR >= 90% of the teacher's", share, TARGETS["student_sr_share"], f"{100 * share:.0f}%")
    gain = pairs["student - student-alone"]
    rows.append(
        {
            "target": f"distilled minus alone >= +{TARGETS['distill_gain']:g} SR, its interval above 0",
            "measured": interval("student - student-alone"),
            "met": bool(gain["diff"] >= TARGETS["distill_gain"] and gain["lo"] > 0),
        }
    )
    params = s["params_no_embed"] / t["params_no_embed"]
    add(
        "student parameters <= 10% of the teacher's (without the word table)",
        params,
        TARGETS["student_params_share"],
        f"{100 * params:.1f}% ({100 * s['params'] / t['params']:.0f}% with it)",
        at_most=True,
    )
    one = one_s["steps_per_s"] / one_t["steps_per_s"]
    many = s["steps_per_s"] / t["steps_per_s"]
    episode = results["rollout_speed"]["ratio"]
    add(
        "student steps/s >= 5x the teacher's (real episodes, batch 1, FP32, one thread)",
        episode["median"],
        TARGETS["student_speedup"],
        f"{episode['median']:.1f}x (spread {100 * episode['spread']:.1f}% over {len(episode['repeats'])} passes); "
        f"the benchmark step: {one:.1f}x at one thread"
        + (f", {many:.1f}x at {results['threads']} threads" if results["threads"] > 1 else ""),
    )
    return rows


COMPARISONS = (("student", "student-alone"), ("teacher", "student-alone"), ("student", "teacher"))


@dataclass
class DemoEvaluation:
    """The three models and a random walk on one split: their predictions, scores and pace, and the paired
    comparisons ``"a - b"`` of COMPARISONS (``qad.eval.compare.paired_comparison``'s SR and SPL)."""

    data: Any
    split: str
    evals: list
    scored: dict
    paces: dict
    comparisons: dict
    slots: dict  # slot_diversity_of


def _evaluate(root: Path, models: Models, stages: Stages, seed: int, progress, split: str) -> DemoEvaluation:
    from .eval.compare import paired_comparison, path_groups
    from .eval.evaluator import evaluate, parse_predictions
    from .train.data import load_data

    data = load_data(root, "r2r", [split])
    episodes = data.splits[split]
    n = len(episodes)
    houses = len({ep.scan for ep in episodes})
    where = f"{n} episodes in {houses} house{'s' * (houses != 1)}"
    stages.start("evaluation", f"teacher, both students and a random walk on {split}, {where}")
    bar = _bar(3 * n, "evaluate", progress)
    paces = {}

    def evaluate_model(name: str, left: int):
        t = time.time()
        ev = evaluate_run(
            models.checkpoints[name], data, split, 15, bar=bar or _Counted(), batch_size=EVAL_BATCH, backend="torch"
        )
        took = time.time() - t
        stages.estimate(stages.elapsed() + left * took / n, f"{took / n:.2f} s an episode for the {name}")
        batch_steps = sum(
            max(len(p["trajectory"]) for p in ev.predictions[i : i + EVAL_BATCH]) - 1
            for i in range(0, len(ev.predictions), EVAL_BATCH)
        )
        paces[name] = took / max(1, batch_steps)  # seconds a step of a batch
        ev.name = name
        return ev

    try:
        evals = [
            evaluate_model("teacher", 2 * n),
            evaluate_model("student", n),
            evaluate_model("student-alone", 0),
            evaluate_baseline("random", data, split, seed),
        ]
    finally:
        if bar is not None:
            bar.close()
    graphs = {scan: data.graphs[scan] for scan in {ep.scan for ep in episodes}}
    scored = {ev.name: evaluate(graphs, episodes, parse_predictions(ev.predictions, ev.name)) for ev in evals}
    groups = path_groups(episodes, scored["student"]["per_episode"])
    comparisons = {
        f"{a} - {b}": paired_comparison(scored[a]["per_episode"], scored[b]["per_episode"], groups)
        for a, b in COMPARISONS
    }
    slots = slot_diversity_of(models, data, split)
    stages.done()
    return DemoEvaluation(data, split, evals, scored, paces, comparisons, slots)


def slot_diversity_of(models: Models, data, split: str, n_episodes: int = SLOT_EPISODES) -> dict:
    """The teacher's and the distilled student's query slots over their own greedy rollouts of the first
    ``n_episodes`` of ``split``: ``{model: {branch: {"mean_cos", "eff_rank", "k"}}}`` (qad.eval.slots)."""
    from .agent.envs import env_for
    from .eval.slots import measure_slots
    from .train.runs import load_run_model

    episodes = data.splits[split][:n_episodes]
    out = {}
    for name in ("teacher", "student"):
        model = load_run_model(models.checkpoints[name])
        out[name] = measure_slots(model, env_for(data, 15, model), episodes, data.tokenizer).overall
    return out


def _efficiency(models: Models, stages: Stages, ev: "DemoEvaluation", progress) -> tuple[dict, dict, dict, dict]:
    """Params, GFLOPs and steps/s of the teacher and the students at this machine's threads and at one, and the
    real-episode speed of the teacher and the distilled student: ``(configs, at N threads, at one thread,
    rollout_speed)``."""
    from .eval.efficiency import benchmark

    configs = {name: _config_of(models.checkpoints[name]) for name in ("teacher", "student", "student-alone")}
    if configs["student-alone"] == configs["student"]:
        del configs["student-alone"]  # the same architecture: the student's numbers are its numbers
    repeats, warmup = 20, 5
    steps = 2 * (warmup + repeats + math.ceil(repeats / 5)) + 2  # both thread counts; then GFLOPs
    paces = ev.paces
    guess = steps * sum(paces.values()) / 10  # a batch step of the evaluation: some 10 of batch 1
    # and the real episodes: some 6 decisions each, (1 + SPEED_REPEATS) passes of the student and the teacher
    guess += 6 * SPEED_EPISODES * (1 + SPEED_REPEATS) * (paces["student"] + paces["teacher"]) / 10
    threads = torch.get_num_threads()
    stages.start(
        "efficiency",
        f"Params, GFLOPs and steps/s of both, at {f'{threads} threads and at ' if threads > 1 else ''}one "
        f"({warmup} + {repeats} steps each), and {SPEED_EPISODES} real episodes of the student and the teacher",
        guess,
        "from the evaluation's pace",
    )
    timer = TimeBar(guess, "efficiency", progress)
    try:
        eff = benchmark(list(configs), threads=threads, repeats=repeats, warmup=warmup, configs=configs)
        one = benchmark(list(configs), threads=1, repeats=repeats, warmup=warmup, configs=configs, clock="cpu")
        speed = rollout_speed(models, ev.data, ev.split)
    finally:
        torch.set_num_threads(threads)
        timer.close()
    for measured in (eff["models"], one["models"]):
        measured.setdefault("student-alone", measured["student"])
    stages.done()
    return configs, eff, one, speed


def rollout_speed(models: Models, data, split: str) -> dict:
    """Real-episode steps/s of the distilled student and the teacher (``qad bench rollout``: the inference engine's
    ``torch`` backend, batch 1, one thread, CPU clock, the two in strict alternation over ``SPEED_EPISODES`` episodes
    of ``split``, ``SPEED_REPEATS`` passes): ``{"protocol", "rows", "ratio"}``, ``ratio`` the student's over the
    teacher's (median over the passes, its spread and the passes' values)."""
    from .eval.rollout_bench import bench_rollout
    from .train.runs import load_run_model

    threads = torch.get_num_threads()
    nets = {name: load_run_model(models.checkpoints[name]) for name in ("student", "teacher")}
    try:
        measured = bench_rollout(
            nets, data, split, ("torch",), repeats=SPEED_REPEATS, episodes=SPEED_EPISODES, threads=1, clock="cpu"
        )
    finally:
        torch.set_num_threads(threads)
    ratio = next(r for r in measured["ratios"] if r["ratio"] == "torch: student / teacher")
    rows = [
        {k: r[k] for k in ("model", "steps_per_s", "steps_per_s_repeats", "spread", "phase_ms")}
        for r in measured["rows"]
    ]
    return {"protocol": measured["protocol"], "rows": rows, "ratio": ratio}


def _evaluate_and_report(
    out: Path, root: Path, models: Models, stages: Stages, seed, progress, log, t0, split: str
) -> None:
    from .eval.evaluator import write_predictions

    ev = _evaluate(root, models, stages, seed, progress, split)
    configs, eff, one, speed = _efficiency(models, stages, ev, progress)
    stages.start("report", "figures, episode pages, report.md and report.html", 10, "a few pictures")
    (out / "preds").mkdir(exist_ok=True)
    for e in ev.evals:
        write_predictions(out / "preds" / f"{e.name}.json", e.predictions)
    results = {
        "split": split,
        "num_episodes": len(ev.data.splits[split]),
        "models": eff["models"],
        "models_1_thread": one["models"],
        "rollout_speed": speed,
        "threads": torch.get_num_threads(),
        "results": {e.name: e.summary for e in ev.evals},
        "comparisons": {
            name: {k: c[k] for k in ("sr", "spl") if k in c} | {"num_episodes": c["num_episodes"]}
            for name, c in ev.comparisons.items()
        },
        "slots": ev.slots,
        "protocol": eff["protocol"],
        "made": models.made,
    }
    results["targets"] = targets({**results, "comparisons": {k: v["sr"] for k, v in results["comparisons"].items()}})
    atomic_write_text(out / "results.json", json.dumps(results, indent=1))
    pictures = _figures(out, ev, eff, models)
    md, html = _write_report(out, root, ev, results, configs, pictures, models, eff, one, t0)
    stages.done()
    summary(log, out, Path(md), Path(html), results, time.time() - t0)


def _figures(out: Path, ev: DemoEvaluation, eff: dict, models: Models) -> dict:
    """The report's pictures: the learning curves of the two students (and the teacher), a trajectory, the
    trade-off chart, each model's training curves and the query alignment."""
    from .train.curves import learning_curve, plateau
    from .viz.charts import plot_curves, plot_learning_curves, plot_tradeoff
    from .viz.queries import plot_query_pca, plot_query_similarity
    from .viz.trajectory import plot_trajectory

    figs = out / "figures"
    labels = {"student": "distilled student", "student-alone": "student alone", "teacher": "teacher"}
    curves = {labels[name]: learning_curve(models.runs[name]) for name in ("student", "student-alone", "teacher")}
    tops = {label: plateau(curve, ("val_unseen/spl", "val_unseen/sr"), PATIENCE) for label, curve in curves.items()}
    ep = ev.data.splits[ev.split][0]
    paths = {
        e.name: [t[0] for t in p["trajectory"]]
        for e in ev.evals[:2]
        for p in e.predictions
        if p["instr_id"] == ep.instr_id
    }
    pictures: dict[str, Any] = {
        "learning": plot_learning_curves(curves, figs / "learning_curves.png", plateaus=tops),
        "trajectory": plot_trajectory(
            ev.data.graphs[ep.scan],
            paths,
            figs / "trajectory.png",
            reference=ep.path,
            instruction=ep.instruction,
            goals=ep.goals,
            title=ep.instr_id,
        ),
        "curves_teacher": plot_curves(models.logs["teacher"], figs / "curves_teacher.png"),
        "curves_student": plot_curves(models.logs["student"], figs / "curves_student.png"),
        "curves_alone": plot_curves(models.logs["student-alone"], figs / "curves_student_alone.png"),
    }
    rows = [
        {
            "name": e.name,
            "sr": e.summary["sr"],
            "gflops": eff["models"][e.name]["gflops"],
            "params": eff["models"][e.name]["params_no_embed"],
        }
        for e in ev.evals[:2]
    ]
    pictures["tradeoff"] = plot_tradeoff(rows, figs / "tradeoff.png")
    pairs = query_pairs(models.checkpoints["teacher"], models.checkpoints["student"], ev.data, ev.split)
    if pairs:
        t = {k: v[0] for k, v in pairs.items()}
        s = {k: v[1] for k, v in pairs.items()}
        pictures["query_similarity"] = plot_query_similarity(t, s, figs / "query_similarity.png")
        pictures["query_pca"] = plot_query_pca(t, s, figs / "query_pca.png")
    pictures["plateaus"] = tops
    return pictures


def _say_pair(d: dict) -> str:
    interval = f"95% interval [{d['lo']:+.2f}, {d['hi']:+.2f}] over reference paths"
    return f"{d['diff']:+.2f} SR ({interval}, sign test p = {d['p']:.3g})"


LABELS = {"student": "student (distilled)", "student-alone": "student without the teacher"}


def _report_tables(ev: DemoEvaluation, results: dict, eff: dict, one: dict, plateaus: dict) -> dict[str, list]:
    """The report's tables as rows: results, plateaus, targets, slots."""
    threads = results["threads"]
    episode = {r["model"]: r["steps_per_s"] for r in results["rollout_speed"]["rows"]}
    table = []
    for e in ev.evals:
        m, m1 = eff["models"].get(e.name), one["models"].get(e.name)
        table.append(
            {
                "model": LABELS.get(e.name, e.name),
                **{k: round(e.summary.get(k, float("nan")), 2) for k in ("sr", "spl", "osr", "ne", "tl")},
                "params_M": round(m["params_no_embed"] / 1e6, 2) if m else "",
                "gflops": round(m["gflops"], 2) if m else "",
                f"steps_per_s ({threads} thr.)": round(m["steps_per_s"], 1) if m else "",
                "steps_per_s (1 thr.)": round(m1["steps_per_s"], 1) if m1 else "",
                "real-episode steps_per_s (1 thr.)": round(episode[e.name], 1) if e.name in episode else "",
            }
        )
    plateau_rows = [
        {
            "model": label,
            "best val SR": round(top.values.get("val_unseen/sr", float("nan")), 2),
            "at iteration": top.iter,
            "training minutes": round(top.seconds / 60, 1),
            "plateau": "reached" if top.reached else f"not yet ({top.validations_after} validations after it)",
        }
        for label, top in plateaus.items()
    ]
    slot_rows = [
        {
            "model": LABELS.get(name, name),
            "branch": branch,
            "mean pairwise cosine": round(o["mean_cos"], 3),
            "effective rank": f"{o['eff_rank']:.1f} of {o['k']}",
        }
        for name, branches in ev.slots.items()
        for branch, o in branches.items()
    ]
    goal_rows = [{**r, "met": "yes" if r["met"] else "NO"} for r in results["targets"]]
    return {"results": table, "plateaus": plateau_rows, "slots": slot_rows, "targets": goal_rows}


def _verdict(gain: dict) -> str:
    if gain["lo"] > 0:
        return "distillation beats training the student alone here"
    if gain["hi"] < 0:
        return "training the student alone beats distillation here"
    return "this evaluation cannot tell the two apart"


def _write_report(out, root, ev: DemoEvaluation, results, configs, pictures, models, eff, one, t0):
    from .viz import Section, write_report
    from .viz.episode import episode_pages

    rows = _report_tables(ev, results, eff, one, pictures["plateaus"])
    table, plateau_rows, goal_rows, slot_rows = rows["results"], rows["plateaus"], rows["targets"], rows["slots"]
    pair = {name: c["sr"] for name, c in ev.comparisons.items()}
    n, split = results["num_episodes"], ev.split
    gain = pair["student - student-alone"]
    verdict = _verdict(gain)
    unseen = (
        "houses never trained on nor used to choose a checkpoint"
        if split != "val_unseen"
        else "the split that chose each `best/`"
    )
    sections = [
        Section(
            "Distillation against training alone",
            f"On {split} ({n} episodes, {unseen}): distilled student "
            f"minus the same student trained without the teacher: {_say_pair(gain)}: **{verdict}**. Teacher minus "
            f"the student alone: {_say_pair(pair['teacher - student-alone'])}; distilled student minus the teacher: "
            f"{_say_pair(pair['student - teacher'])}. The curves: validation SR (val_unseen, the episodes that "
            f"chose each `best/`) against iterations and training minutes; a star marks the best validation, filled "
            f"once {PATIENCE} validations after it brought no gain.",
            tables=[plateau_rows],
            images=[pictures["learning"]],
        ),
        Section(
            f"Results ({split})",
            "SR/SPL/OSR in %, NE/TL in metres; Params in millions without the word-embedding table, GFLOPs "
            "(batch 8, thop) and steps/s (batch 1, FP32) from `qad bench efficiency`'s protocol.",
            tables=[table],
        ),
        Section("Targets", "What the demo sets out to show, against what this run measured.", tables=[goal_rows]),
        Section(
            "Query slots",
            f"How many directions the K navigable query slots carry, over each model's own decisions on the first "
            f"{SLOT_EPISODES} {split} episodes: the mean cosine between different slots (1: all one direction) and "
            "the effective rank (K: as many directions as slots). `qad bench slots --run RUN` measures any run.",
            tables=[slot_rows] if slot_rows else [],
        ),
        Section(
            "What ran",
            f"The world {root}; a QAD teacher ({_describe(configs['teacher'])}), a student "
            f"({_describe(configs['student'])}) distilled from it in two stages (NTD in pretraining, NTD + "
            f"policy KL in fine-tuning), and the same student trained without the teacher: {models.made}. All "
            f"evaluated live here, greedily, on {split} beside a random walk. Total time {time.time() - t0:.0f} s. "
            "`qad demo --from-scratch` retrains all three.",
        ),
        Section(
            "A trajectory",
            f"Teacher and student on the first {split} episode; the green band is the reference path.",
            images=[pictures["trajectory"]],
        ),
        Section("Accuracy vs cost", "", images=[pictures["tradeoff"]]),
        Section(
            "Training curves",
            "The teacher, the distilled student (fine-tuning) and the student without the teacher.",
            images=[pictures["curves_teacher"], pictures["curves_student"], pictures["curves_alone"]],
        ),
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
    ep = ev.data.splits[split][0]
    sections.append(
        episode_pages(
            out, models.checkpoints["teacher"], ev.data, split, [ep], student_run=models.checkpoints["student"]
        )
    )
    return write_report(out, "qad demo", sections)


def _describe(config) -> str:
    """A config in a few words: text encoder, width, depths, query slots."""
    text = f"{config.text_layers} text layers" if config.text_layers else "no text layer (the word embeddings only)"
    return (
        f"{'frozen ' if config.text_frozen else ''}{config.text_encoder or 'MiniLM'} text encoder with {text}; a "
        f"{config.hidden_size}-wide navigator at depths {config.text_layers}/{config.pano_layers}/{config.nqg_layers}/"
        f"{config.iqa_layers}, K_L = {config.num_local_queries}, K_G = {config.num_global_queries}"
    )


def _config_of(checkpoint: Path):
    from .models import NavigatorConfig
    from .train.runs import checkpoint_dir

    return NavigatorConfig.from_json_file(checkpoint_dir(checkpoint) / "config.json")


class _Counted:
    """A bar that only counts (``evaluate_run`` then goes batch by batch, as with a bar)."""

    def update(self, n: int) -> None:
        pass


def summary(log, out: Path, md: Path, html: Path, results: dict, seconds: float) -> None:
    """What to open, the headline numbers, and the targets."""
    sr = results["results"]
    log(f"[demo] done in {say_time(seconds)}. Open:")
    log(f"  report    {html}  (also {md.name})")
    pages = sorted((out / "episodes").glob("*.html"))
    if pages:
        log(f"  episodes  {pages[0]}" + (f"  (+{len(pages) - 1} more)" if len(pages) > 1 else ""))
    log(f"  results   {out / 'results.json'}")
    log(f"  preds     {out / 'preds'}")
    line = f"  {results['split']} SR ({results['num_episodes']} episodes): " + ", ".join(
        f"{k} {sr[k]['sr']:.1f}" for k in ("teacher", "student", "student-alone", "random") if k in sr and "sr" in sr[k]
    )
    log(line)
    gain = results["comparisons"]["student - student-alone"]["sr"]
    log(f"  distilled minus alone: {_say_pair(gain)}")
    for row in results.get("targets", []):
        log(f"  {'met' if row['met'] else 'NOT met'}: {row['target']}: {row['measured']}")
