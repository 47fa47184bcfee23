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
from dataclasses import replace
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
    from .data.annotations import load_episodes
    from .data.graph import GraphStore
    from .data.root import resolve_data_root
    from .eval.compare import paired_comparison, path_groups
    from .eval.evaluator import evaluate, load_predictions
    from .eval.metrics import DEFAULT_PROTOCOL
    from .models.config import PAPER_SWITCHES
    from .train.runs import checkpoint_dir, model_config
    from .train.tasks import get_task
    from .viz.report import markdown_table

    task = get_task(dataset)
    names = check_additions(additions, dataset)
    for flag, value in (("iters", iters), ("batch_size", batch_size), ("resamples", resamples)):
        if value < 1:
            raise ConfigError(f"{flag} {value}: expected an integer >= 1")
    if max_episodes is not None and max_episodes < 1:
        raise ConfigError(f"max_episodes {max_episodes}: expected an integer >= 1")
    root = resolve_data_root(None if data_root is None else str(data_root))
    out = Path(out)
    graphs = GraphStore(root)
    episodes = load_episodes(root, dataset, eval_split, graphs)
    if max_episodes is not None:
        episodes = episodes[:max_episodes]
    if not episodes or not all(ep.has_goal for ep in episodes):
        raise ConfigError(f"split {eval_split} of {root}: no episodes with goals to score (a test split?)")
    ids = [ep.instr_id for ep in episodes]

    base_cfg = model_config(BASELINE_PRESET)
    variants = {BASELINE: base_cfg}
    variants.update({name: base_cfg.replace(**{name: True}) for name in names})
    variants[ALL] = model_config(ALL_PRESET)
    train_cfg = stage_config(
        RECIPE,
        dataset=dataset,
        iters=iters,
        seed=seed,
        batch_size=batch_size,
        val_every=iters,  # one validation, at the end: best/ is the final weights, chosen on nothing
        val_max_episodes=val_max_episodes,
    )
    (out / "configs").mkdir(parents=True, exist_ok=True)
    runs: dict[str, Path] = {}
    for i, (name, cfg) in enumerate(variants.items(), 1):
        cfg_file = out / "configs" / f"{name}.json"
        atomic_write_text(cfg_file, cfg.to_json())
        run = out / name
        _check_reuse(run, train_cfg, cfg, root)
        log(f"[{i}/{len(variants)}] {name}")
        runs[name] = train_stage(run, log, str(cfg_file), train_cfg, data_root=str(root), progress=progress)

    scored: dict[str, dict] = {}
    preds: dict[str, Path] = {}
    for name, run in runs.items():
        preds[name] = _predictions(run, name, root, dataset, eval_split, ids, out, log)
        scored[name] = evaluate(graphs, episodes, load_predictions(preds[name]), protocol=DEFAULT_PROTOCOL)

    keys = ["sr", "spl", "ndtw", "ne"] + (["rgs", "rgspl"] if task.grounding else [])
    labels = {"sr": "SR", "spl": "SPL", "ndtw": "nDTW", "ne": "NE", "rgs": "RGS", "rgspl": "RGSPL"}
    base = scored[BASELINE]["per_episode"]
    rows: list[dict[str, Any]] = []
    for name, result in scored.items():
        summary = result["summary"]
        state = json.loads((runs[name] / "last" / "trainer_state.json").read_text())
        switches = {k: bool(getattr(variants[name], k)) for k in PAPER_SWITCHES}
        row: dict[str, Any] = {
            "name": name,
            "on": [k for k, v in switches.items() if v],
            **{k: summary.get(k) for k in keys},
            "num_episodes": summary["num_episodes"],
            "iters": int(state["iter"]),
            "train_seconds": training_seconds(runs[name]),
            "run": str(runs[name]),
            "checkpoint": checkpoint_dir(runs[name]).name,
            "config": str(out / "configs" / f"{name}.json"),
            "preds": str(preds[name]),
        }
        if name != BASELINE:
            comparison = paired_comparison(
                result["per_episode"], base, path_groups(episodes, base), resamples=resamples
            )
            for k in ("sr", "spl"):
                c = comparison[k]
                row.update({f"{k}_diff": c["diff"], f"{k}_lo": c["lo"], f"{k}_hi": c["hi"]})
            row.update(
                sr_p=comparison["sr"]["p"], sr_a_only=comparison["sr"]["a_only"], sr_b_only=comparison["sr"]["b_only"]
            )
            row["comparison"] = comparison
        rows.append(row)

    def title(name: str) -> str:
        return {BASELINE: f"paper ({BASELINE_PRESET})", ALL: f"all additions ({ALL_PRESET})"}.get(name, f"+ {name}")

    table = []
    for row in rows:
        cells: dict[str, Any] = {"variant": title(row["name"])}
        cells.update({labels[k]: _fmt(row[k]) for k in keys})
        for k in ("sr", "spl"):
            diff = row.get(f"{k}_diff")
            cells[f"Δ{labels[k]}"] = _fmt(diff, signed=True)
            cells[f"Δ{labels[k]} 95% CI"] = None if diff is None else f"[{row[f'{k}_lo']:+.2f}, {row[f'{k}_hi']:+.2f}]"
            if k == "sr":
                cells["sign p (SR)"] = (
                    None if diff is None else f"{row['sr_p']:.3g} ({row['sr_a_only']} vs {row['sr_b_only']})"
                )
        cells.update({"iters": row["iters"], "train s": f"{row['train_seconds']:.1f}"})
        table.append(cells)
    n_groups = len(set(path_groups(episodes, base)))
    header = (
        f"Data root {root}, dataset {dataset}, split {eval_split} ({len(ids)} episodes"
        f"{'' if max_episodes is None else f', the first {max_episodes}'}, {n_groups} reference paths); "
        f"{BASELINE_PRESET} and one addition each, all = {ALL_PRESET}; {iters} iterations at batch {batch_size}, "
        f"seed {seed}, recipe {RECIPE} (teacher forcing), validation on {val_max_episodes or 'all'} episodes at the "
        f"end; greedy, best checkpoint, {DEFAULT_PROTOCOL} protocol. Δ: the variant minus the paper baseline, "
        f"95% bootstrap interval over reference paths ({resamples} resamples), sign test on the discordant episodes "
        f"(variant-only vs baseline-only successes)."
    )
    rerun = (
        f"Rerun a comparison: `qad evaluate --data-root {root} --dataset {dataset} --split {eval_split} "
        f"--preds {out / 'preds' / (names[0] + '.json')} --against {out / 'preds' / (BASELINE + '.json')}"
        f"{' --only-present' if max_episodes is not None else ''}`."
    )
    md = markdown_table(table)
    atomic_write_text(out / "additions.md", f"# qad bench additions\n\n{header}\n\n{md}\n\n{rerun}\n")
    result = {
        "data_root": str(root),
        "dataset": dataset,
        "split": eval_split,
        "num_episodes": len(ids),
        "max_episodes": max_episodes,
        "iters": iters,
        "batch_size": batch_size,
        "seed": seed,
        "recipe": RECIPE,
        "val_max_episodes": val_max_episodes,
        "protocol": DEFAULT_PROTOCOL,
        "resamples": resamples,
        "baseline": BASELINE_PRESET,
        "all": ALL_PRESET,
        "additions": names,
        "header": header,
        "rows": rows,
        "markdown": md,
        "written": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    atomic_write_text(out / "additions.json", json.dumps(result, indent=1) + "\n")
    log(f"wrote {out / 'additions.md'} and {out / 'additions.json'}")
    return result
