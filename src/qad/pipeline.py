"""End-to-end pipelines on top of the stages: ``qad demo`` (and the steps ``qad reproduce`` shares).

Every step writes into its own folder of the run directory and is skipped when that folder already
holds a finished result, so a second run reuses what the first built (and a killed run resumes).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from .paths import atomic_write_text
from .train.runs import stage_done

STAGE_DEFAULTS = dict(data_root=None, dataset="r2r", seed=0, device="cpu", config="teacher-small", iters=100,
                      init=None, resume=False, batch_size=None, lr=None, val_every=None, val_max_episodes=None,
                      train_config=None, blind=False, no_progress=False, alg=None, tasks=None, time_budget=None)


def stage_args(**kw) -> argparse.Namespace:
    """The arguments a training stage reads, as the command line would give them."""
    unknown = set(kw) - set(STAGE_DEFAULTS) - {"out", "teacher", "student_config", "pretrain_iters", "alpha",
                                               "weighting", "branches", "no_ntd", "no_kl", "method"}
    if unknown:
        raise TypeError(f"unknown stage option(s): {', '.join(sorted(unknown))}")
    return argparse.Namespace(**{**STAGE_DEFAULTS, "teacher": None, "student_config": "student-small",
                                 "pretrain_iters": None, "alpha": None, "weighting": None, "branches": None,
                                 "no_ntd": False, "no_kl": False, "method": None, **kw})


TEACHER_LR, STUDENT_LR = 5e-4, 1e-3


def write_recipe(path: Path, lr: float) -> str:
    """The CPU training recipe of docs/results.md as a train-config file: teacher forcing, the text
    encoder at a tenth of ``lr``, bfloat16 autocast where the CPU computes it natively."""
    atomic_write_text(path, json.dumps({"train_alg": "imitation", "lr": lr, "text_lr_mult": 0.1, "warmup_iters": 5,
                                        "amp_cpu": "auto", "val_splits": ["val_unseen"]}))
    return str(path)


def train_stage(out: Path, log, **kw) -> Path:
    """Train (or resume, or reuse) one run; returns its directory."""
    from .train.runs import train_from_args

    if stage_done(out):
        log(f"reusing {out}")
        return out
    resume = (out / "last").exists()
    log(f"{'resuming' if resume else 'training'} {out.name} ({kw.get('config')}, {kw.get('iters')} iterations)")
    train_from_args(stage_args(out=str(out), resume=resume, **kw), stage="train")
    return out


def distill_stage(out: Path, teacher: Path, log, **kw) -> Path:
    from .train.runs import distill_from_args

    if (out / "best").exists() and stage_done(out / "finetune"):
        log(f"reusing {out}")
        return out
    log(f"distilling {teacher.name} into {kw.get('student_config', 'student-small')} at {out}")
    distill_from_args(stage_args(out=str(out), teacher=str(teacher), resume=(out / "finetune").exists(), **kw))
    return out


@dataclass
class Evaluation:
    name: str
    summary: dict
    predictions: list


def evaluate_run(run: Path, data, split: str, max_steps: int) -> Evaluation:
    from .train.runs import load_run_model
    from .eval.rollouts import evaluate_split

    model = load_run_model(run)
    summary, _, preds = evaluate_split(model, data, split, max_steps=max_steps)
    return Evaluation(run.name, summary, preds)


def evaluate_baseline(agent: str, data, split: str, seed: int = 0) -> Evaluation:
    from .eval.baselines import run_baseline
    from .eval.evaluator import evaluate, parse_predictions

    episodes = data.splits[split]
    graphs = {s: data.graphs[s] for s in {e.scan for e in episodes}}
    preds = run_baseline(agent, graphs, episodes, seed)
    return Evaluation(agent, evaluate(graphs, episodes, parse_predictions(preds, f"{agent} baseline"))["summary"], preds)


def query_pairs(teacher_run: Path, student_run: Path, data, split: str, n_episodes: int = 8) -> dict:
    """Teacher and student navigable queries at the first step of the student's greedy rollout on the same
    states: ``{"local": (T [K,d], S [K,d]), "global": ...}`` (student queries through its NTD projection)."""
    from .env import NavEnv
    from .agent.rollout import rollout
    from .train.runs import load_run_model

    from .train.distill import load_query_projection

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


def _log(msg: str) -> None:
    print(msg, flush=True)


def run_demo(out: str | Path, iters: int = 60, distill_iters: int = 60, seed: int = 0, log=_log,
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
    common = dict(data_root=str(root), seed=seed, val_every=max(1, iters // 2), val_max_episodes=40, batch_size=16,
                  no_progress=False)
    teacher = train_stage(out / "teacher", log, config="teacher-small", iters=iters,
                          train_config=write_recipe(out / "recipe-teacher.json", TEACHER_LR), **common)
    student = distill_stage(out / "student", teacher, log, student_config="student-small", iters=distill_iters,
                            pretrain_iters=max(1, distill_iters // 6),
                            train_config=write_recipe(out / "recipe-student.json", STUDENT_LR),
                            **{**common, "val_every": max(1, distill_iters // 2)})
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


BUDGETS = {
    "tiny": dict(pretrain=1, teacher=2, distill_pretrain=1, student=2, batch=2, val_max=3, speed_repeats=2),
    "small": dict(pretrain=0, teacher=100, distill_pretrain=20, student=60, batch=8, val_max=100, speed_repeats=20),
    "full": dict(pretrain=1000, teacher=2000, distill_pretrain=500, student=1000, batch=8, val_max=None,
                 speed_repeats=20),
}
TEACHERS = {  # name: (preset, overrides)
    "teacher (QAD)": ("teacher-small", {}),
    "dense (DUET-style)": ("dense-small", {}),
    "shared queries": ("shared-small", {}),
    "teacher w/o NQG": ("teacher-small", {"use_nqg": False}),
    "teacher w/o IQA": ("teacher-small", {"use_iqa": False}),
}
STUDENTS = {  # name: distillation options (None: trained without a teacher)
    "student (NTD + KL)": {},
    "student w/o NTD": {"no_ntd": True},
    "student w/o policy KL": {"no_kl": True},
    "student w/o distillation": None,
    "student, uniform NTD weights": {"weighting": "uniform"},
    "student, MAGIC-style": {"method": "magic"},
    "student, NTD global only": {"branches": ["global"]},
    "student, NTD local only": {"branches": ["local"]},
}
TABLES = {
    "interaction designs": ["dense (DUET-style)", "shared queries", "teacher (QAD)"],
    "core ablations": ["teacher (QAD)", "teacher w/o NQG", "teacher w/o IQA", "student (NTD + KL)",
                       "student w/o NTD", "student w/o policy KL", "student w/o distillation",
                       "student, uniform NTD weights", "student, MAGIC-style"],
    "distillation targets": ["student, NTD global only", "student, NTD local only", "student (NTD + KL)"],
}


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-").replace("--", "-")


def _mean_std(values: list[float]) -> tuple[float, float]:
    import statistics

    return statistics.fmean(values), statistics.pstdev(values) if len(values) > 1 else 0.0


def run_reproduce(data_root, out, budget: str = "small", seeds=(0,), dataset: str = "r2r",
                  student_preset: str = "student-small", log=_log) -> dict:
    """Teachers (QAD, dense, shared, ablations), students (distillation ablations and targets), evaluation
    and efficiency, over seeds; writes ``tables.md`` and ``tables.json`` into ``out``."""
    from .eval.efficiency import benchmark
    from .models import NavigatorConfig
    from .train.runs import model_config
    from .train.tasks import get_task
    from .train.data import load_data

    if budget not in BUDGETS:
        from .errors import ConfigError

        raise ConfigError(f"unknown budget {budget!r}: choose from {', '.join(BUDGETS)}")
    b = BUDGETS[budget]
    out = Path(out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    task = get_task(dataset)
    keys = ["sr", "spl", "osr", "ne"] + (["ndtw", "sdtw"] if dataset == "rxr" else []) + \
        (["rgs", "rgspl"] if task.grounding else [])
    data = load_data(data_root, dataset, ["val_unseen"])
    metrics: dict[str, list[dict]] = {}
    configs: dict[str, NavigatorConfig] = {}
    teacher_recipe = write_recipe(out / "recipe-teacher.json", TEACHER_LR)
    student_recipe = write_recipe(out / "recipe-student.json", STUDENT_LR)
    for seed in seeds:
        common = dict(data_root=str(data_root), dataset=dataset, seed=seed, batch_size=b["batch"],
                      val_max_episodes=b["val_max"], no_progress=True)
        runs: dict[str, Path] = {}
        for name, (preset, overrides) in TEACHERS.items():
            cfg_file = out / "configs" / f"{_slug(name)}.json"
            cfg_file.write_text(model_config(preset).replace(**overrides).to_json())
            run = out / f"seed{seed}" / _slug(name)
            init = None
            if b["pretrain"]:
                from .train.runs import train_from_args
                from .train.stages import pretrain_modules, pretrain_step_factory

                pre = run.parent / f"{run.name}-pretrain"
                if not stage_done(pre):
                    train_from_args(stage_args(out=str(pre), config=str(cfg_file), iters=b["pretrain"],
                                               val_every=b["pretrain"], resume=(pre / "last").exists(), **common),
                                    stage="pretrain", step_factory=pretrain_step_factory(), modules_fn=pretrain_modules)
                init = str(pre)
            runs[name] = train_stage(run, log, config=str(cfg_file), init=init, iters=b["teacher"],
                                     val_every=b["teacher"], train_config=teacher_recipe, **common)
        for name, options in STUDENTS.items():
            run = out / f"seed{seed}" / _slug(name)
            if options is None:
                runs[name] = train_stage(run, log, config=student_preset, iters=b["student"], val_every=b["student"],
                                         train_config=student_recipe, **common)
            else:
                runs[name] = distill_stage(run, runs["teacher (QAD)"], log, student_config=student_preset,
                                           iters=b["student"], pretrain_iters=b["distill_pretrain"],
                                           val_every=b["student"], train_config=student_recipe,
                                           **{**common, **options})
        for name, run in runs.items():
            ev = evaluate_run(run, data, "val_unseen", task.max_steps)
            metrics.setdefault(name, []).append(ev.summary)
            configs[name] = NavigatorConfig.from_json_file(run / "best" / "config.json")
        log(f"[reproduce] seed {seed} done")
    eff = benchmark(list(configs), threads=torch.get_num_threads(), repeats=b["speed_repeats"],
                    warmup=min(5, b["speed_repeats"]), configs=configs)["models"]
    rows: dict[str, dict] = {}
    for name, summaries in metrics.items():
        row = {"model": name, "seeds": len(summaries)}
        for k in keys:
            mean, std = _mean_std([s.get(k, float("nan")) for s in summaries])
            row[k], row[f"{k}_std"] = round(mean, 2), round(std, 2)
        row.update(params_M=round(eff[name]["params_no_embed"] / 1e6, 2), gflops=round(eff[name]["gflops"], 2),
                   steps_per_s=round(eff[name]["steps_per_s"], 1))
        rows[name] = row
    tables = {title: [rows[n] for n in names] for title, names in TABLES.items()}
    from .viz.report import markdown_table

    md = [f"# qad reproduce ({dataset}, budget {budget}, seeds {' '.join(map(str, seeds))})", "",
          f"Data root: {data_root}. Metrics on val_unseen (mean and population std over seeds); Params without "
          "the word-embedding table; GFLOPs (thop, batch 8) and steps/s (batch 1) under the paper's protocol.", ""]
    for title, table in tables.items():
        md += [f"## {title}", "", markdown_table(table), ""]
    atomic_write_text(out / "tables.md", "\n".join(md))
    atomic_write_text(out / "tables.json", json.dumps({"budget": budget, "seeds": list(seeds), "dataset": dataset,
                                                       "tables": tables}, indent=1))
    log(f"[reproduce] wrote {out / 'tables.md'} and {out / 'tables.json'}")
    return tables
