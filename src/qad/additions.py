"""``qad bench additions``: what each addition to the paper does, at equal budgets.

A paper-mode baseline (``teacher-paper-small``: ``PAPER_SWITCHES``, the formulas as written), the same preset
with one addition switched on per run, and all of them on (``teacher-small``'s defaults), each trained with the
same recipe (``TRAIN_PRESETS["demo-teacher"]``: teacher forcing), seed, iterations and batch; then greedy
predictions of every run's best checkpoint on the evaluation split, scored by the official protocol, and the
paired difference of each against the baseline (``qad.eval.compare.paired_comparison``, the comparison of
``qad evaluate --against``). Runs are reused when finished and resumed when interrupted (``qad.pipeline``'s
``train_stage``), predictions when they are newer than their checkpoint.

Layout of ``out``: one run directory per variant (``paper``, each addition's name, ``all``), ``configs/NAME.json``
(each variant's model config), ``preds/NAME.json`` (its predictions, as ``qad predict`` writes them),
``additions.md`` and ``additions.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

from .errors import ConfigError
from .paths import atomic_write_text
from .pipeline import evaluate_run, stage_config, train_stage

BASELINE_PRESET = "teacher-paper-small"  # PAPER_SWITCHES all off
ALL_PRESET = "teacher-small"  # the same widths with every addition on (the defaults)
RECIPE = "demo-teacher"  # TRAIN_PRESETS: teacher forcing, as qad reproduce trains its teachers
GOAL_ONLY = ("obj_text_match",)  # scores object tokens: only goal datasets (REVERIE, SOON) have them
BASELINE, ALL = "paper", "all"


def addition_names() -> list[str]:
    """Every addition: the model switches ``PAPER_SWITCHES`` turns off."""
    from .models.config import PAPER_SWITCHES

    return list(PAPER_SWITCHES)


def default_additions(dataset: str) -> list[str]:
    """The additions that apply to ``dataset``: all of them on goal datasets, all but ``GOAL_ONLY`` elsewhere."""
    from .train.tasks import get_task

    grounding = get_task(dataset).grounding
    return [name for name in addition_names() if grounding or name not in GOAL_ONLY]


def check_additions(names: Sequence[str] | None, dataset: str) -> list[str]:
    """``names`` (None: ``default_additions``) checked, duplicates dropped; an unknown name, or one that does not
    apply to ``dataset``, is a ConfigError."""
    if names is None:
        return default_additions(dataset)
    known, applies = addition_names(), default_additions(dataset)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"unknown addition(s) {', '.join(unknown)}: choose from {', '.join(known)}")
    idle = [n for n in names if n not in applies]
    if idle:
        raise ConfigError(
            f"addition(s) {', '.join(idle)} do nothing on {dataset} (goal datasets only): "
            f"choose from {', '.join(applies)}"
        )
    if not names:
        raise ConfigError("no additions given")
    return list(dict.fromkeys(names))


def training_seconds(run: Path) -> float:
    """Wall seconds a run's training sessions took, from its ``log.jsonl``: each session (a resumed one starts
    its clock again) counted to its last iteration record (validation and checkpoint saves after it not)."""
    total, last, last_iter = 0.0, 0.0, -1
    try:
        lines = (run / "log.jsonl").read_text().splitlines()
    except OSError:
        return 0.0
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if not isinstance(record, dict) or "elapsed" not in record or "iter" not in record:
            continue
        elapsed, it = float(record["elapsed"]), int(record["iter"])
        if elapsed < last or it <= last_iter:  # a new session: its clock started again
            total += last
        last, last_iter = elapsed, it
    return round(total + last, 1)


def _check_reuse(run: Path, train_cfg, model_cfg, data_root: Path) -> None:
    """A run already under ``run`` must be of this variant's model and training configs and of ``data_root`` (the
    budgets are equal only then): another is a ConfigError naming what differs."""
    from .models import NavigatorConfig
    from .paths import read_json
    from .train.config import TRAIN_PRESETS, TrainConfig

    if (run / "run.json").exists():
        recorded = read_json(run / "run.json")
        where = recorded.get("data_root") if isinstance(recorded, dict) else None
        if where and Path(where).resolve() != data_root.resolve():
            raise ConfigError(f"{run} was trained on {where}, not on {data_root}: choose another --out")
    if (run / "train_config.json").exists():
        saved = TrainConfig.load(run / "train_config.json").to_dict()
        # what this command sets (amp_cpu "auto" is resolved as the run starts)
        fields = {"dataset", "iters", "seed", "batch_size", "val_every", "val_max_episodes", *TRAIN_PRESETS[RECIPE]}
        wanted = {k: v for k, v in train_cfg.to_dict().items() if k in fields and k != "amp_cpu"}
        differ = [f"{k} {saved.get(k)!r} (asked {v!r})" for k, v in wanted.items() if saved.get(k) != v]
        if differ:
            raise ConfigError(
                f"{run} was trained with other training options ({'; '.join(differ)}): choose another --out"
            )
    for name in ("last", "best"):
        if (run / name / "config.json").exists():
            saved = NavigatorConfig.from_json_file(run / name / "config.json").to_dict()
            free = ("img_feat_dim", "obj_feat_dim", "text_encoder")  # set from the data at the start of a run
            differ = [
                f"{k} {saved[k]!r} (asked {v!r})"
                for k, v in model_cfg.to_dict().items()
                if k not in free and saved[k] != v
            ]
            if differ:
                raise ConfigError(f"{run} holds another model ({'; '.join(differ)}): choose another --out")
            return


def _predictions(run: Path, name: str, data_root: Path, dataset: str, split: str, ids: list[str], out: Path, log):
    """``out/preds/name.json``: greedy predictions of ``run``'s best checkpoint on the first ``ids`` of ``split``,
    reused when they are of these episodes and newer than the checkpoint."""
    from .eval.evaluator import write_predictions
    from .models import NavigatorConfig
    from .paths import read_json
    from .train.config import TrainConfig
    from .train.data import load_data
    from .train.runs import checkpoint_dir

    file = out / "preds" / f"{name}.json"
    ckpt = checkpoint_dir(run)
    if file.exists() and file.stat().st_mtime >= (ckpt / "model.safetensors").stat().st_mtime:
        records = read_json(file)
        if isinstance(records, list) and [r.get("instr_id") for r in records if isinstance(r, dict)] == ids:
            log(f"reusing {file}")
            return file
    mcfg = NavigatorConfig.from_json_file(ckpt / "config.json")
    tcfg = TrainConfig.load(run / "train_config.json")
    data = load_data(
        data_root,
        dataset,
        [split],
        blind=tcfg.blind,
        img_feat_dim=mcfg.img_feat_dim,
        obj_feat_dim=mcfg.obj_feat_dim or mcfg.img_feat_dim,
        tokenizer_path=mcfg.text_encoder,
        progress=False,
    )
    by_id = {ep.instr_id: ep for ep in data.splits[split]}
    data = replace(data, splits={**data.splits, split: [by_id[i] for i in ids]})
    log(f"predicting {split} ({len(ids)} episodes) with {ckpt}")
    ev = evaluate_run(run, data, split, tcfg.max_steps)
    file.parent.mkdir(parents=True, exist_ok=True)
    write_predictions(file, ev.predictions, dataset)
    return file


def _fmt(value: float | None, signed: bool = False) -> str | None:
    if value is None:
        return None
    return f"{value:+.2f}" if signed else f"{value:.2f}"


def _log(msg: str) -> None:
    print(msg, flush=True)


LABELS = {"sr": "SR", "spl": "SPL", "ndtw": "nDTW", "ne": "NE", "rgs": "RGS", "rgspl": "RGSPL"}


@dataclass(frozen=True)
class AdditionsSpec:
    """What ``qad bench additions`` runs: the data, the variants' additions, the equal budget, the scoring.

    ``data_root`` resolved (``resolve_data_root``); ``additions`` checked (``check_additions``); ``max_episodes``
    None: the whole ``split``."""

    data_root: Path
    out: Path
    iters: int
    batch_size: int
    seed: int
    dataset: str
    additions: list[str]
    split: str = "val_unseen"
    max_episodes: int | None = None
    val_max_episodes: int | None = None
    resamples: int = 2000


@dataclass
class AdditionsResult:
    """What ``qad bench additions`` measured, apart from its rendering (``additions_markdown``, ``to_dict``).

    ``rows``: one per variant, baseline first, all last (``_variant_row``); ``keys``: the metrics of the rows;
    ``num_groups``: the reference paths of the ``num_episodes`` scored episodes."""

    spec: AdditionsSpec
    num_episodes: int
    num_groups: int
    keys: list[str]
    rows: list[dict[str, Any]]
    written: str = field(default_factory=lambda: time.strftime("%Y-%m-%d %H:%M:%S"))

    def to_dict(self) -> dict:
        """What ``additions.json`` holds (and ``run_additions`` returns): the settings, ``header``, ``rows`` and
        ``markdown``."""
        s = self.spec
        return {
            "data_root": str(s.data_root),
            "dataset": s.dataset,
            "split": s.split,
            "num_episodes": self.num_episodes,
            "max_episodes": s.max_episodes,
            "iters": s.iters,
            "batch_size": s.batch_size,
            "seed": s.seed,
            "recipe": RECIPE,
            "val_max_episodes": s.val_max_episodes,
            "protocol": _protocol(),
            "resamples": s.resamples,
            "baseline": BASELINE_PRESET,
            "all": ALL_PRESET,
            "additions": s.additions,
            "header": additions_header(self),
            "rows": self.rows,
            "markdown": additions_table(self),
            "written": self.written,
        }


def _protocol() -> str:
    from .eval.metrics import DEFAULT_PROTOCOL

    return DEFAULT_PROTOCOL


def _title(name: str) -> str:
    return {BASELINE: f"paper ({BASELINE_PRESET})", ALL: f"all additions ({ALL_PRESET})"}.get(name, f"+ {name}")


def _table_cells(row: dict[str, Any], keys: list[str]) -> dict[str, Any]:
    """One row of the markdown table: the variant's scores, its differences from the baseline with their
    intervals and the sign test, its iterations and training seconds."""
    cells: dict[str, Any] = {"variant": _title(row["name"])}
    cells.update({LABELS[k]: _fmt(row[k]) for k in keys})
    for k in ("sr", "spl"):
        diff = row.get(f"{k}_diff")
        cells[f"Δ{LABELS[k]}"] = _fmt(diff, signed=True)
        cells[f"Δ{LABELS[k]} 95% CI"] = None if diff is None else f"[{row[f'{k}_lo']:+.2f}, {row[f'{k}_hi']:+.2f}]"
        if k == "sr":
            cells["sign p (SR)"] = (
                None if diff is None else f"{row['sr_p']:.3g} ({row['sr_a_only']} vs {row['sr_b_only']})"
            )
    cells.update({"iters": row["iters"], "train s": f"{row['train_seconds']:.1f}"})
    return cells


def additions_table(result: AdditionsResult) -> str:
    """The markdown table of ``result``'s rows."""
    from .viz.report import markdown_table

    return markdown_table([_table_cells(row, result.keys) for row in result.rows])


def additions_header(result: AdditionsResult) -> str:
    """The paragraph above the table: the data, the budgets, the protocol and what Δ means."""
    s = result.spec
    return (
        f"Data root {s.data_root}, dataset {s.dataset}, split {s.split} ({result.num_episodes} episodes"
        f"{'' if s.max_episodes is None else f', the first {s.max_episodes}'}, {result.num_groups} reference paths); "
        f"{BASELINE_PRESET} and one addition each, all = {ALL_PRESET}; {s.iters} iterations at batch "
        f"{s.batch_size}, seed {s.seed}, recipe {RECIPE} (teacher forcing), validation on "
        f"{s.val_max_episodes or 'all'} episodes at the end; greedy, best checkpoint, {_protocol()} protocol. Δ: the "
        f"variant minus the paper baseline, 95% bootstrap interval over reference paths ({s.resamples} resamples), "
        f"sign test on the discordant episodes (variant-only vs baseline-only successes)."
    )


def additions_markdown(result: AdditionsResult) -> str:
    """``additions.md``: the header, the table and the ``qad evaluate`` command that reruns a comparison."""
    s = result.spec
    rerun = (
        f"Rerun a comparison: `qad evaluate --data-root {s.data_root} --dataset {s.dataset} --split {s.split} "
        f"--preds {s.out / 'preds' / (s.additions[0] + '.json')} --against {s.out / 'preds' / (BASELINE + '.json')}"
        f"{' --only-present' if s.max_episodes is not None else ''}`."
    )
    return f"# qad bench additions\n\n{additions_header(result)}\n\n{additions_table(result)}\n\n{rerun}\n"


def _check_budgets(iters: int, batch_size: int, resamples: int, max_episodes: int | None) -> None:
    for flag, value in (("iters", iters), ("batch_size", batch_size), ("resamples", resamples)):
        if value < 1:
            raise ConfigError(f"{flag} {value}: expected an integer >= 1")
    if max_episodes is not None and max_episodes < 1:
        raise ConfigError(f"max_episodes {max_episodes}: expected an integer >= 1")


def _eval_episodes(root: Path, dataset: str, split: str, max_episodes: int | None, graphs) -> list:
    """The first ``max_episodes`` of ``split`` (None: all); a ConfigError when they have no goals to score."""
    from .data.annotations import load_episodes

    episodes = load_episodes(root, dataset, split, graphs)
    if max_episodes is not None:
        episodes = episodes[:max_episodes]
    if not episodes or not all(ep.has_goal for ep in episodes):
        raise ConfigError(f"split {split} of {root}: no episodes with goals to score (a test split?)")
    return episodes


def _variants(names: list[str]) -> dict:
    """The model config of every variant: the baseline, one per addition in ``names``, all."""
    from .train.runs import model_config

    base_cfg = model_config(BASELINE_PRESET)
    variants = {BASELINE: base_cfg}
    variants.update({name: base_cfg.replace(**{name: True}) for name in names})
    variants[ALL] = model_config(ALL_PRESET)
    return variants


def _train_variants(variants: dict, train_cfg, root: Path, out: Path, progress: bool, log) -> dict[str, Path]:
    """Train (or reuse, or resume) every variant's run under ``out``, writing ``out/configs/NAME.json``."""
    (out / "configs").mkdir(parents=True, exist_ok=True)
    runs: dict[str, Path] = {}
    for i, (name, cfg) in enumerate(variants.items(), 1):
        cfg_file = out / "configs" / f"{name}.json"
        atomic_write_text(cfg_file, cfg.to_json())
        run = out / name
        _check_reuse(run, train_cfg, cfg, root)
        log(f"[{i}/{len(variants)}] {name}")
        runs[name] = train_stage(run, log, str(cfg_file), train_cfg, data_root=str(root), progress=progress)
    return runs


def _variant_row(name: str, result: dict, run: Path, cfg, preds: Path, keys: list[str], out: Path) -> dict:
    """A variant's row without its comparison: the switches on, the scores of ``keys``, its budget and files."""
    from .models.config import PAPER_SWITCHES
    from .train.runs import checkpoint_dir

    summary = result["summary"]
    state = json.loads((run / "last" / "trainer_state.json").read_text())
    switches = {k: bool(getattr(cfg, k)) for k in PAPER_SWITCHES}
    return {
        "name": name,
        "on": [k for k, v in switches.items() if v],
        **{k: summary.get(k) for k in keys},
        "num_episodes": summary["num_episodes"],
        "iters": int(state["iter"]),
        "train_seconds": training_seconds(run),
        "run": str(run),
        "checkpoint": checkpoint_dir(run).name,
        "config": str(out / "configs" / f"{name}.json"),
        "preds": str(preds),
    }


def _add_comparison(row: dict, per_episode, base, groups, resamples: int) -> None:
    """``row`` gains the paired difference of ``per_episode`` against the baseline's ``base``: ``sr_diff`` /
    ``spl_diff`` with their 95% intervals, the sign test of SR and the whole ``comparison``."""
    from .eval.compare import paired_comparison

    comparison = paired_comparison(per_episode, base, groups, resamples=resamples)
    for k in ("sr", "spl"):
        c = comparison[k]
        row.update({f"{k}_diff": c["diff"], f"{k}_lo": c["lo"], f"{k}_hi": c["hi"]})
    row.update(sr_p=comparison["sr"]["p"], sr_a_only=comparison["sr"]["a_only"], sr_b_only=comparison["sr"]["b_only"])
    row["comparison"] = comparison


def run_additions(
    data_root: str | Path | None,
    out: str | Path,
    iters: int,
    batch_size: int,
    seed: int,
    *,
    dataset: str = "r2r",
    additions: Sequence[str] | None = None,
    eval_split: str = "val_unseen",
    max_episodes: int | None = None,
    val_max_episodes: int | None = None,
    resamples: int = 2000,
    progress: bool = False,
    log: Callable[[str], None] = _log,
) -> dict:
    """Train the paper-mode baseline, one run per addition and all additions at equal budgets into ``out``, score
    them on ``eval_split`` (its first ``max_episodes``; None: all), and write ``additions.md`` and
    ``additions.json``; returns what the JSON holds (``rows``: one per variant, baseline first, all last, with
    ``sr_diff``/``spl_diff`` = the variant minus the baseline, their 95% bootstrap intervals over reference paths
    and the sign test of SR). ``data_root`` None: the built-in world; ``additions`` None: those that apply to the
    dataset (``default_additions``)."""
    from .data.root import resolve_data_root

    names = check_additions(additions, dataset)
    _check_budgets(iters, batch_size, resamples, max_episodes)
    spec = AdditionsSpec(
        data_root=resolve_data_root(None if data_root is None else str(data_root)),
        out=Path(out),
        iters=iters,
        batch_size=batch_size,
        seed=seed,
        dataset=dataset,
        additions=names,
        split=eval_split,
        max_episodes=max_episodes,
        val_max_episodes=val_max_episodes,
        resamples=resamples,
    )
    return write_additions(measure_additions(spec, progress, log), log)


def measure_additions(
    spec: AdditionsSpec, progress: bool = False, log: Callable[[str], None] = _log
) -> AdditionsResult:
    """Train (or reuse) every variant's run of ``spec``, predict with it and score it against the baseline: the
    typed result that ``additions_markdown`` and ``AdditionsResult.to_dict`` render (nothing rendered or written
    here but the runs, their configs and predictions)."""
    from .data.graph import GraphStore
    from .eval.compare import path_groups
    from .eval.evaluator import evaluate, load_predictions
    from .train.tasks import get_task

    root, out = spec.data_root, spec.out
    graphs = GraphStore(root)
    episodes = _eval_episodes(root, spec.dataset, spec.split, spec.max_episodes, graphs)
    ids = [ep.instr_id for ep in episodes]
    variants = _variants(spec.additions)
    train_cfg = stage_config(
        RECIPE,
        dataset=spec.dataset,
        iters=spec.iters,
        seed=spec.seed,
        batch_size=spec.batch_size,
        val_every=spec.iters,  # one validation, at the end: best/ is the final weights, chosen on nothing
        val_max_episodes=spec.val_max_episodes,
    )
    runs = _train_variants(variants, train_cfg, root, out, progress, log)
    scored: dict[str, dict] = {}
    preds: dict[str, Path] = {}
    for name, run in runs.items():
        preds[name] = _predictions(run, name, root, spec.dataset, spec.split, ids, out, log)
        scored[name] = evaluate(graphs, episodes, load_predictions(preds[name]), protocol=_protocol())

    keys = ["sr", "spl", "ndtw", "ne"] + (["rgs", "rgspl"] if get_task(spec.dataset).grounding else [])
    base = scored[BASELINE]["per_episode"]
    groups = path_groups(episodes, base)
    rows: list[dict[str, Any]] = []
    for name, scores in scored.items():
        row = _variant_row(name, scores, runs[name], variants[name], preds[name], keys, out)
        if name != BASELINE:
            _add_comparison(row, scores["per_episode"], base, groups, spec.resamples)
        rows.append(row)
    return AdditionsResult(spec=spec, num_episodes=len(ids), num_groups=len(set(groups)), keys=keys, rows=rows)


def write_additions(result: AdditionsResult, log: Callable[[str], None] = _log) -> dict:
    """Write ``result`` as ``additions.md`` and ``additions.json`` under its ``out``; returns what the JSON holds."""
    out = result.spec.out
    atomic_write_text(out / "additions.md", additions_markdown(result))
    data = result.to_dict()
    atomic_write_text(out / "additions.json", json.dumps(data, indent=1) + "\n")
    log(f"wrote {out / 'additions.md'} and {out / 'additions.json'}")
    return data
