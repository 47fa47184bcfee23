"""End-to-end pipelines on top of the stages: ``qad reproduce``, and the steps ``qad demo`` (``qad.demo``) shares.

Every step writes into its own folder of the run directory and is skipped when that folder already
holds a finished result, so a second run reuses what the first built (and a killed run resumes).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from .paths import atomic_write_text
from .train.runs import stage_done


def stage_config(recipe=None, dataset: str = "r2r", iters: int = 100, seed: int = 0, **fields):
    """A stage's TrainConfig: the ``recipe`` (a ``TRAIN_PRESETS`` name or a dict of options), the stage's
    ``fields`` over it (None: not given), the dataset's defaults for the rest."""
    from .train.config import make_train_config

    given = {k: v for k, v in fields.items() if v is not None}
    return make_train_config(recipe, "command line", dataset=dataset, iters=iters, seed=seed, **given)


def same_run(out: Path, train_cfg) -> None:
    """ConfigError when ``out`` holds a run of other training options than ``train_cfg`` (``rundir.TRAINED``: not
    those a run resolves itself): a finished or stopped run is reused or resumed only as what it is."""
    from .train.rundir import TRAINED, same_record

    same_record(out / "train_config.json", train_cfg.to_dict(), "run", only=TRAINED)


def train_stage(
    out: Path, log, model_cfg, train_cfg, data_root=None, init=None, progress: bool = True, **run_kw
) -> Path:
    """Train (or resume, or reuse) one run of ``model_cfg`` with ``train_cfg``; returns its directory. A run there of
    other training options is refused (``same_run``), never reused or resumed as if it were this one."""
    from .train.runs import train

    same_run(out, train_cfg)
    if stage_done(out):
        log(f"reusing {out}")
        return out
    resume = (out / "last").exists()
    log(f"{'resuming' if resume else 'training'} {out.name} ({model_cfg}, {train_cfg.iters} iterations)")
    train(out, train_cfg, model_cfg, data_root, init=init, resume=resume, progress=progress, **run_kw)
    return out


def distill_stage(
    out: Path,
    teacher: Path,
    log,
    student_cfg,
    train_cfg,
    pretrain_cfg,
    options: dict,
    data_root=None,
    progress: bool = True,
) -> Path:
    """Distil (or resume, or reuse) ``teacher`` into a ``student_cfg`` student (``qad.train.runs.distill``); stages
    of other training options are refused (``same_run``)."""
    from .train.runs import distill_student

    same_run(out / "finetune", train_cfg)
    if pretrain_cfg is not None:
        same_run(out / "pretrain", pretrain_cfg)
    if (out / "best").exists() and stage_done(out / "finetune"):
        log(f"reusing {out}")
        return out
    log(f"distilling {teacher.name} into {student_cfg} at {out}")
    distill_student(
        out,
        teacher,
        student_cfg,
        train_cfg,
        pretrain_cfg,
        options=options,
        data_root=data_root,
        resume=(out / "finetune").exists(),
        progress=progress,
    )
    return out


@dataclass
class Evaluation:
    name: str
    summary: dict
    predictions: list


def evaluate_run(
    run: Path, data, split: str, max_steps: int, bar=None, batch_size: int = 16, backend: str = "eager"
) -> Evaluation:
    """Greedy rollouts of ``run``'s best weights on ``split``. ``bar`` (a tqdm-like ``update(n)``): fed batch by
    batch; the batches, hence the numbers, are those of one ``evaluate_split`` call. ``backend``: ``eager`` (the
    training loop's rollout) or one of the inference engine's (``agent.engine``: the same actions)."""
    from .eval.metrics import summarize
    from .eval.rollouts import evaluate_split
    from .train.runs import load_run_model

    model, runner = load_run_model(run), None
    if backend != "eager":
        from .agent.engine import Engine, greedy_rollout

        model, runner = Engine(model, backend, threads=torch.get_num_threads()), greedy_rollout
    if bar is None:
        summary, _, preds = evaluate_split(
            model, data, split, batch_size=batch_size, max_steps=max_steps, runner=runner
        )
        return Evaluation(run.name, summary, preds)
    episodes, scores, preds = data.splits[split], [], []
    for start in range(0, len(episodes), batch_size):
        part = replace(data, splits={**data.splits, split: episodes[start : start + batch_size]})
        _, more_scores, more_preds = evaluate_split(
            model, part, split, batch_size=batch_size, max_steps=max_steps, runner=runner
        )
        scores += more_scores
        preds += more_preds
        bar.update(len(part.splits[split]))
    return Evaluation(run.name, summarize(scores) if scores else {}, preds)


def evaluate_baseline(agent: str, data, split: str, seed: int = 0) -> Evaluation:
    from .eval.baselines import run_baseline
    from .eval.evaluator import evaluate, parse_predictions

    episodes = data.splits[split]
    graphs = {s: data.graphs[s] for s in {e.scan for e in episodes}}
    preds = run_baseline(agent, graphs, episodes, seed)
    return Evaluation(
        agent, evaluate(graphs, episodes, parse_predictions(preds, f"{agent} baseline"))["summary"], preds
    )


def _log(msg: str) -> None:
    print(msg, flush=True)


def say_time(seconds: float) -> str:
    """``41 s``, ``3 min 41 s``, ``1 h 5 min``."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    m, s = divmod(s, 60)
    if m < 60:
        return f"{m} min {s} s" if s else f"{m} min"
    h, m = divmod(m, 60)
    return f"{h} h {m} min"


def say_estimate(seconds: float) -> str:
    """An estimate, rounded as one: ``about 40 s``, ``about 4 min``, ``about 1 h 10 min``."""
    if seconds < 10:
        return f"about {max(1, round(seconds))} s"
    if seconds < 60:
        return f"about {5 * round(seconds / 5)} s"
    if seconds < 3600:
        return f"about {int(round(seconds / 60))} min"
    return f"about {say_time(60 * round(seconds / 60))}"


class Stages:
    """The stage lines of a pipeline: ``[i/n] name: what (about X)`` as a stage starts, ``[i/n] name: done in
    Y`` as it ends, ``[i/n] name: reused (0 s)`` for one already done. A stage whose estimate is measured once
    it runs (``estimate`` from another thread) prints its start line then; ``done`` prints it first if the
    estimate never came (with the estimate ``done`` is given, else none)."""

    def __init__(self, names: list[str], log=_log):
        self.names, self.log, self.lock = names, log, threading.Lock()
        self.current: str | None = None
        self.pending: str | None = None
        self.t0 = 0.0
        self.times: dict[str, float] = {}

    def _current(self) -> str:
        assert self.current is not None  # start() or reused() came first
        return self.current

    def _head(self, name: str) -> str:
        return f"[{self.names.index(name) + 1}/{len(self.names)}] {name}"

    def start(self, name: str, what: str, estimate: float | None = None, how: str = "") -> None:
        """Begin ``name``; ``estimate`` (seconds) None: it comes later, through ``estimate``."""
        self.current, self.t0 = name, time.time()
        self.pending = what
        if estimate is not None:
            self.estimate(estimate, how)

    def estimate(self, seconds: float, how: str = "") -> None:
        with self.lock:
            if self.pending is None:
                return
            self.log(
                f"{self._head(self._current())}: {self.pending} ({say_estimate(seconds)}{', ' + how if how else ''})"
            )
            self.pending = None

    def elapsed(self) -> float:
        return time.time() - self.t0

    def done(self, note: str = "") -> float:
        took = self.elapsed()
        with self.lock:
            if self.pending is not None:
                self.log(f"{self._head(self._current())}: {self.pending}")
                self.pending = None
            self.log(f"{self._head(self._current())}: done in {say_time(took)}{'; ' + note if note else ''}")
        self.times[self._current()] = took
        return took

    def reused(self, name: str, what: str = "reused") -> None:
        self.current = name
        self.log(f"{self._head(name)}: {what} (0 s)")
        self.times[name] = 0.0


def _start_iter(run: Path) -> int:
    """The iteration a run's next training starts at: its ``last/`` checkpoint's, else 0."""
    try:
        return int(json.loads((run / "last" / "trainer_state.json").read_text())["iter"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


class IterationClock:
    """Estimates a training stage's time from its first logged iterations: watches the ``log.jsonl`` of each
    ``(run, iterations)`` part in turn (the lines written from now on), and at the first iteration record calls
    ``tell(seconds, how)`` with the time so far plus that pace times the iterations left (of that part and the
    parts after it); ``time_budget_s`` caps it. ``stop`` reads the logs one last time."""

    def __init__(self, parts: list[tuple[Path, int]], tell, time_budget_s: float | None = None, every: float = 0.5):
        self.parts = [(run, total, _start_iter(run)) for run, total in parts]
        self.sizes = {
            run: (run / "log.jsonl").stat().st_size if (run / "log.jsonl").exists() else 0 for run, _, _ in self.parts
        }
        self.tell, self.budget, self.every = tell, time_budget_s, every
        self.t0, self.told = time.time(), False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _first_record(self, run: Path) -> dict | None:
        try:
            with open(run / "log.jsonl") as fh:
                fh.seek(self.sizes[run])
                text = fh.read()
        except OSError:
            return None
        for line in text.splitlines():
            try:
                record = json.loads(line)
            except ValueError:
                return None  # a line still being written
            if isinstance(record, dict) and "lr" in record and "elapsed" in record and "iter" in record:
                return record
        return None

    def poll(self) -> bool:
        if self.told:
            return True
        for i, (run, total, start) in enumerate(self.parts):
            record = self._first_record(run)
            if record is None or record["iter"] <= start:
                continue
            ran = record["iter"] - start
            pace = record["elapsed"] / ran
            left = (total - record["iter"]) + sum(t - s for _, t, s in self.parts[i + 1 :])
            seconds = time.time() - self.t0 + pace * max(0, left)
            if self.budget is not None:
                seconds = min(seconds, self.budget + time.time() - self.t0)
            self.told = True
            self.tell(seconds, f"{pace:.1f} s an iteration over the first {ran}")
            return True
        return False

    def _watch(self) -> None:
        while not self._stop.wait(self.every):
            if self.poll():
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.poll()


class TimeBar:
    """A progress bar of elapsed time against an estimate (seconds), for a step that reports no progress of
    its own; ``None`` when off."""

    def __init__(self, seconds: float, desc: str, enabled: bool):
        self.bar: Any = None  # a tqdm bar when enabled
        if not enabled:
            return
        from tqdm import tqdm

        self.total = max(1, math.ceil(seconds))
        self.bar = tqdm(
            total=self.total,
            desc=desc,
            unit="s",
            file=sys.stderr,
            dynamic_ncols=True,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n}/{total} s (estimated)",
        )
        self._stop = threading.Event()
        self.t0 = time.time()
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._thread.start()

    def _tick(self) -> None:
        while not self._stop.wait(0.5):
            self.bar.update(min(self.total - 1, int(time.time() - self.t0)) - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self._stop.set()
            self._thread.join()
            self.bar.update(self.total - self.bar.n)
            self.bar.close()


BUDGETS: dict[str, dict[str, Any]] = {
    "tiny": dict(pretrain=1, teacher=2, distill_pretrain=1, student=2, batch=2, val_max=3, speed_repeats=2),
    "small": dict(pretrain=0, teacher=100, distill_pretrain=20, student=60, batch=8, val_max=100, speed_repeats=20),
    "full": dict(
        pretrain=1000, teacher=2000, distill_pretrain=500, student=1000, batch=8, val_max=None, speed_repeats=20
    ),
}
TEACHERS = {  # name: (preset, overrides)
    "teacher (QAD)": ("teacher-small", {}),
    "dense (DUET-style)": ("dense-small", {}),
    "shared queries": ("shared-small", {}),
    "teacher w/o NQG": ("teacher-small", {"use_nqg": False}),
    "teacher w/o IQA": ("teacher-small", {"use_iqa": False}),
}
STUDENTS = {  # name: distillation options, TrainConfig fields (None: trained without a teacher)
    "student (NTD + KL)": {},
    "student w/o NTD": {"use_ntd": False},
    "student w/o policy KL": {"use_kl": False},
    "student w/o distillation": None,
    "student, uniform NTD weights": {"ntd_weighting": "uniform"},
    "student, MAGIC-style": {"distill_method": "magic"},
    "student, NTD global only": {"ntd_branches": ["global"]},
    "student, NTD local only": {"ntd_branches": ["local"]},
}
TABLES = {
    "interaction designs": ["dense (DUET-style)", "shared queries", "teacher (QAD)"],
    "core ablations": [
        "teacher (QAD)",
        "teacher w/o NQG",
        "teacher w/o IQA",
        "student (NTD + KL)",
        "student w/o NTD",
        "student w/o policy KL",
        "student w/o distillation",
        "student, uniform NTD weights",
        "student, MAGIC-style",
    ],
    "distillation targets": ["student, NTD global only", "student, NTD local only", "student (NTD + KL)"],
}


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-").replace("--", "-")


def _mean_std(values: list[float]) -> tuple[float, float]:
    import statistics

    return statistics.fmean(values), statistics.pstdev(values) if len(values) > 1 else 0.0


@dataclass(frozen=True)
class ReproduceSpec:
    """What ``qad reproduce`` runs: the data, where, the budget (a ``BUDGETS`` name), the seeds, the student."""

    data_root: Any
    out: Path
    budget: str = "small"
    seeds: tuple[int, ...] = (0,)
    dataset: str = "r2r"
    student_preset: str = "student-small"


@dataclass
class ReproduceResult:
    """What ``qad reproduce`` measured, apart from its rendering (``reproduce_markdown``, ``to_dict``): ``tables``
    maps each ``TABLES`` title to its rows (one per model: the metrics' mean and ``_std`` over seeds, params,
    GFLOPs and steps/s)."""

    spec: ReproduceSpec
    tables: dict[str, list[dict]]

    def to_dict(self) -> dict:
        """What ``tables.json`` holds."""
        s = self.spec
        return {"budget": s.budget, "seeds": list(s.seeds), "dataset": s.dataset, "tables": self.tables}


def reproduce_markdown(result: ReproduceResult) -> str:
    """``tables.md``: a title, what the numbers are, one section and markdown table per ``TABLES`` title."""
    from .viz.report import markdown_table

    s = result.spec
    md = [
        f"# qad reproduce ({s.dataset}, budget {s.budget}, seeds {' '.join(map(str, s.seeds))})",
        "",
        f"Data root: {s.data_root}. Metrics on val_unseen (mean and population std over seeds); Params without "
        "the word-embedding table; GFLOPs (thop, batch 8) and steps/s (batch 1) under the paper's protocol.",
        "",
    ]
    for title, table in result.tables.items():
        md += [f"## {title}", "", markdown_table(table), ""]
    return "\n".join(md)


def write_reproduce(result: ReproduceResult, log=_log) -> None:
    """Write ``result`` as ``tables.md`` and ``tables.json`` into its ``out``."""
    out = result.spec.out
    atomic_write_text(out / "tables.md", reproduce_markdown(result))
    atomic_write_text(out / "tables.json", json.dumps(result.to_dict(), indent=1))
    log(f"[reproduce] wrote {out / 'tables.md'} and {out / 'tables.json'}")


def _metric_keys(dataset: str) -> list[str]:
    """The metrics ``qad reproduce`` reports on ``dataset``."""
    from .train.tasks import get_task

    return (
        ["sr", "spl", "osr", "ne"]
        + (["ndtw", "sdtw"] if dataset == "rxr" else [])
        + (["rgs", "rgspl"] if get_task(dataset).grounding else [])
    )


def _pretrain_teacher(run: Path, cfg_file: Path, b: dict, fields: dict, where: dict) -> str:
    """Pretrain (or reuse) ``run``'s pretraining stage (``<run>-pretrain``) for ``b["pretrain"]`` iterations;
    returns its folder, the teacher's init."""
    from .train.runs import train
    from .train.stages import pretrain_modules, pretrain_step_factory

    pre = run.parent / f"{run.name}-pretrain"
    if not stage_done(pre):
        train(
            pre,
            stage_config(None, iters=b["pretrain"], val_every=b["pretrain"], **fields),
            str(cfg_file),
            resume=(pre / "last").exists(),
            stage="pretrain",
            step_factory=pretrain_step_factory(),
            modules_fn=pretrain_modules,
            **where,
        )
    return str(pre)


def _train_teachers(out: Path, seed: int, b: dict, fields: dict, where: dict, log) -> dict[str, Path]:
    """Every ``TEACHERS`` run of ``seed`` (pretrained first when the budget says so), trained or reused."""
    from .train.runs import model_config

    runs: dict[str, Path] = {}
    for name, (preset, overrides) in TEACHERS.items():
        cfg_file = out / "configs" / f"{_slug(name)}.json"
        cfg_file.write_text(model_config(preset).replace(**overrides).to_json())
        run = out / f"seed{seed}" / _slug(name)
        init = _pretrain_teacher(run, cfg_file, b, fields, where) if b["pretrain"] else None
        runs[name] = train_stage(
            run,
            log,
            str(cfg_file),
            stage_config("demo-teacher", iters=b["teacher"], val_every=b["teacher"], **fields),
            init=init,
            **where,
        )
    return runs


def _train_students(
    out: Path, seed: int, teacher: Path, student_preset: str, b: dict, fields: dict, where: dict, log
) -> dict[str, Path]:
    """Every ``STUDENTS`` run of ``seed``: distilled from ``teacher`` with its options, or trained alone."""
    from .train.config import train_options

    recipe = "demo-student"  # TRAIN_PRESETS
    runs: dict[str, Path] = {}
    for name, options in STUDENTS.items():
        run = out / f"seed{seed}" / _slug(name)
        if options is None:
            runs[name] = train_stage(
                run,
                log,
                student_preset,
                stage_config(recipe, iters=b["student"], val_every=b["student"], **fields),
                **where,
            )
            continue
        recorded = {**train_options(recipe), **options}
        runs[name] = distill_stage(
            run,
            teacher,
            log,
            student_preset,
            stage_config(recorded, iters=b["student"], val_every=b["student"], **fields),
            stage_config(recorded, iters=b["distill_pretrain"], val_every=b["student"], **fields)
            if b["distill_pretrain"] > 0
            else None,
            recorded,
            **where,
        )
    return runs


def _table_rows(metrics: dict[str, list[dict]], eff: dict, keys: list[str]) -> dict[str, dict]:
    """One row per model: each metric's mean and population std over the seeds' ``metrics``, and its cost."""
    rows: dict[str, dict] = {}
    for name, summaries in metrics.items():
        row = {"model": name, "seeds": len(summaries)}
        for k in keys:
            mean, std = _mean_std([s.get(k, float("nan")) for s in summaries])
            row[k], row[f"{k}_std"] = round(mean, 2), round(std, 2)
        row.update(
            params_M=round(eff[name]["params_no_embed"] / 1e6, 2),
            gflops=round(eff[name]["gflops"], 2),
            steps_per_s=round(eff[name]["steps_per_s"], 1),
        )
        rows[name] = row
    return rows


def run_reproduce(
    data_root,
    out,
    budget: str = "small",
    seeds=(0,),
    dataset: str = "r2r",
    student_preset: str = "student-small",
    log=_log,
) -> dict:
    """Teachers (QAD, dense, shared, ablations), students (distillation ablations and targets), evaluation
    and efficiency, over seeds; writes ``tables.md`` and ``tables.json`` into ``out``."""
    spec = ReproduceSpec(data_root, Path(out), budget, tuple(seeds), dataset, student_preset)
    result = measure_reproduce(spec, log)
    write_reproduce(result, log)
    return result.tables


def measure_reproduce(spec: ReproduceSpec, log=_log) -> ReproduceResult:
    """``run_reproduce``'s training, evaluation and efficiency, its tables not rendered nor written (the runs and
    their configs are, under ``spec.out``)."""
    from .eval.efficiency import benchmark
    from .models import NavigatorConfig
    from .train.data import load_data
    from .train.tasks import get_task

    if spec.budget not in BUDGETS:
        from .errors import ConfigError

        raise ConfigError(f"unknown budget {spec.budget!r}: choose from {', '.join(BUDGETS)}")
    b, out, dataset = BUDGETS[spec.budget], spec.out, spec.dataset
    (out / "configs").mkdir(parents=True, exist_ok=True)
    task = get_task(dataset)
    keys = _metric_keys(dataset)
    data = load_data(spec.data_root, dataset, ["val_unseen"])
    metrics: dict[str, list[dict]] = {}
    configs: dict[str, NavigatorConfig] = {}
    for seed in spec.seeds:
        fields: dict[str, Any] = dict(dataset=dataset, seed=seed, batch_size=b["batch"], val_max_episodes=b["val_max"])
        where: dict[str, Any] = dict(data_root=str(spec.data_root), progress=False)
        runs = _train_teachers(out, seed, b, fields, where, log)
        runs.update(_train_students(out, seed, runs["teacher (QAD)"], spec.student_preset, b, fields, where, log))
        for name, run in runs.items():
            ev = evaluate_run(run, data, "val_unseen", task.max_steps)
            metrics.setdefault(name, []).append(ev.summary)
            configs[name] = NavigatorConfig.from_json_file(run / "best" / "config.json")
        log(f"[reproduce] seed {seed} done")
    eff = benchmark(
        list(configs),
        threads=torch.get_num_threads(),
        repeats=b["speed_repeats"],
        warmup=min(5, b["speed_repeats"]),
        configs=configs,
    )["models"]
    rows = _table_rows(metrics, eff, keys)
    return ReproduceResult(spec, {title: [rows[n] for n in names] for title, names in TABLES.items()})
