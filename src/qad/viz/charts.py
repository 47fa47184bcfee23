"""The accuracy–efficiency bubble chart and training curves from a JSONL log."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..data.annotations import read_jsonl
from ..errors import DataError
from ..paths import read_json
from . import figure, save_figure

MAX_BUBBLE_AREA = 2500.0  # points^2 of the largest bubble
RATE_METRICS = ("sr", "spl", "osr", "ndtw", "sdtw", "cls", "acc", "rgs", "rgspl", "success")


def _number(value) -> float | None:
    """``value`` as a finite float, or None (bools, strings, NaN and the like are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def load_rows(results_json: str | os.PathLike) -> list[dict]:
    """Rows ``{name, sr, gflops, params?, ...}`` for :func:`plot_tradeoff` from one merged JSON file.

    Accepted format (keys are matched case-insensitively)::

        {"models":  {NAME: {"gflops": float, "params": int, ...}},   # `qad bench efficiency`'s "models"
         "results": {NAME: {"sr": float, "spl": float, ...}}}        # evaluation summaries, by the same NAME

    A result may also be a whole ``qad evaluate --out`` file (``{"summary": {...}, "per_episode": [...]}``);
    its ``summary`` is used. A row is made for each name in ``results``: its ``models`` entry merged
    with its result (the result wins on a shared key, so a result may carry ``gflops``/``params``
    itself, e.g. numbers quoted from a paper). Names only in ``models`` have no SR and are left out.
    ``sr`` is a percentage (0-100), as ``qad evaluate`` reports it. A row without a numeric ``sr`` or
    a positive ``gflops`` raises DataError naming the file and the name.
    """
    path = Path(results_json)
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise DataError(path, 'expected an object with "results": {name: {"sr", ...}} (and "models")')
    models = data.get("models", {})
    if not isinstance(models, dict):
        raise DataError(path, '"models" must be an object {name: {"gflops", "params"}}')
    rows = []
    for name, result in data["results"].items():
        model = models.get(name, {})
        if isinstance(result, dict) and isinstance(result.get("summary"), dict):
            result = result["summary"]
        if not isinstance(result, dict) or not isinstance(model, dict):
            raise DataError(path, "entry is not an object", record=name)
        row = {k.lower(): v for k, v in model.items()}
        row.update({k.lower(): v for k, v in result.items()})
        sr, gflops = _number(row.get("sr")), _number(row.get("gflops"))
        if sr is None or not 0.0 <= sr <= 100.0:
            raise DataError(path, f"sr must be a percentage in [0, 100], got {row.get('sr')!r}", record=name)
        if gflops is None or gflops <= 0:
            raise DataError(path, "no positive gflops (in models or results)", record=name)
        params = row.get("params")
        if params is not None and not (_number(params) or 0) > 0:  # -2 was labelled "-2M", "lots" left out
            raise DataError(path, f"params must be a positive count, got {params!r}", record=name)
        rows.append({**row, "name": str(name), "sr": sr, "gflops": gflops})
    if not rows:
        raise DataError(path, '"results" is empty')
    if all(r["sr"] <= 1.0 for r in rows) and any(r["sr"] > 0 for r in rows):  # 0.55 drawn as 0.55 %, not 55 %
        shown = ", ".join(f"{r['name']} {r['sr']:g}" for r in rows[:3])
        raise DataError(
            path,
            f"every sr is at most 1 ({shown}): fractions? sr is a percentage (55 for 55 %), as qad evaluate gives it",
        )
    return rows


def _format_params(params) -> str:
    value = _number(params)
    if value is None:
        return ""
    return f"{value / 1e6:.1f}M" if value >= 1e5 else f"{value:g}M"


def plot_tradeoff(rows: list[dict], out: str | os.PathLike, title: str | None = None) -> Path:
    """SR (%) against GFLOPs (log axis); each row a labelled bubble with area proportional to GFLOPs.

    ``rows`` are dicts with ``name``, ``sr`` and ``gflops`` and optionally ``params`` (a count, or
    millions when below 1e5), shown in the label. Reference bubbles in the legend give the scale.
    """
    if not rows:
        raise ValueError("plot_tradeoff needs at least one row")
    names = [str(r["name"]) for r in rows]
    sr = np.array([float(r["sr"]) for r in rows])
    gflops = np.array([float(r["gflops"]) for r in rows])
    if np.any(gflops <= 0) or not np.all(np.isfinite(sr)):
        raise ValueError("every row needs a finite sr and a positive gflops")
    scale = MAX_BUBBLE_AREA / gflops.max()
    palette = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c")
    colors = [palette[k % len(palette)] for k in range(len(rows))]

    fig = figure(7.0, 5.0)
    ax = fig.subplots()
    ax.scatter(gflops, sr, s=gflops * scale, c=colors, alpha=0.45, edgecolors=colors, linewidths=1.5, zorder=3)
    ax.scatter(gflops, sr, s=10, c=colors, zorder=4)
    for k, row in enumerate(rows):
        params = _format_params(row.get("params"))
        label = f"{names[k]}\n{gflops[k]:.3g} GFLOPs" + (f", {params}" if params else "")
        radius = math.sqrt(gflops[k] * scale / math.pi)  # points
        ax.annotate(
            label,
            (gflops[k], sr[k]),
            xytext=(radius * 0.75 + 4, radius * 0.75 + 2),
            textcoords="offset points",
            fontsize=8,
            zorder=5,
        )
    ax.set_xscale("log")
    lo, hi = gflops.min(), gflops.max()
    ax.set_xlim(lo / 2.5, hi * 4.0)
    pad = max(3.0, 0.15 * float(np.ptp(sr)))
    ax.set_ylim(sr.min() - pad, sr.max() + pad * 1.5)
    ax.set_xlabel("GFLOPs (log scale)")
    ax.set_ylabel("SR (%)")
    ax.grid(True, which="both", alpha=0.25)
    refs = sorted({float(f"{v:.1g}") for v in np.geomspace(lo, hi, 3)})
    handles = [ax.scatter([], [], s=v * scale, facecolors="none", edgecolors="#555555", label=f"{v:g}G") for v in refs]
    biggest = 2 * math.sqrt(max(refs) * scale / math.pi)  # diameter in points of the largest reference
    ax.legend(
        handles=handles,
        title="bubble area\n= GFLOPs",
        loc="center left",
        bbox_to_anchor=(1.02, 0.5),
        fontsize=8,
        title_fontsize=8,
        labelspacing=max(1.0, 0.9 * biggest / 8),
        borderpad=1.2,
        handletextpad=max(0.8, 0.5 * biggest / 8),
        frameon=False,
    )
    ax.set_title(title or "Accuracy–efficiency trade-off")
    return save_figure(fig, out)


def _group(key: str) -> str:
    leaf = key.rsplit("/", 1)[-1].lower()
    if "loss" in key.lower():
        return "losses"
    if leaf in ("lr", "learning_rate") or leaf.startswith("lr_"):
        return "learning rate"
    if leaf in RATE_METRICS:
        return "rates"
    return "other"


def plot_curves(jsonl_path: str | os.PathLike, out: str | os.PathLike, keys: list[str] | None = None) -> Path:
    """Training curves from a JSONL log: each line a dict with ``"iter"`` and metrics.

    Numeric fields are grouped into one subplot each: losses (names containing ``loss``), rates
    (``sr``, ``spl``, ``ndtw``, ... after the last ``/``), learning rate (``lr``, log axis) and other;
    non-numeric fields are skipped, non-finite values (a diverged loss) left out and counted in the legend, and
    metrics logged only on some lines (validation) get markers. ``keys`` restricts the metrics drawn.
    """
    path = Path(jsonl_path)
    records = read_jsonl(path)
    series: dict[str, tuple[list[float], list[float]]] = {}
    non_finite: dict[str, int] = {}  # per metric, the NaN/inf values left out (said in its legend)
    for n, rec in enumerate(records, 1):
        if not isinstance(rec, dict) or _number(rec.get("iter")) is None:
            raise DataError(path, 'each line must be an object with a numeric "iter"', record=f"record {n}")
        it = float(rec["iter"])
        for key, raw in rec.items():
            value = _number(raw)
            if key == "iter" or (keys is not None and key not in keys):
                continue
            if value is None and isinstance(raw, float):
                non_finite[key] = non_finite.get(key, 0) + 1
                series.setdefault(key, ([], []))
            elif value is not None:
                xs, ys = series.setdefault(key, ([], []))
                xs.append(it)
                ys.append(value)
    if keys is not None:
        missing = [k for k in keys if k not in series]
        if missing:
            raise DataError(path, f"no numeric values for {', '.join(missing)}")
    if not series:
        raise DataError(path, "no numeric metrics besides iter")
    groups: dict[str, list[str]] = {}
    for key in series:
        groups.setdefault(_group(key), []).append(key)
    order = [g for g in ("losses", "rates", "learning rate", "other") if g in groups]

    fig = figure(7.0, 2.6 * len(order))
    axes = fig.subplots(len(order), 1, squeeze=False, sharex=True)[:, 0]
    for ax, name in zip(axes, order):
        for key in groups[name]:
            xs, ys = series[key]
            sparse = len(xs) < 0.5 * len(records)
            label = f"{key} ({non_finite[key]} non-finite left out)" if key in non_finite else key
            ax.plot(xs, ys, label=label, lw=1.4, marker="o" if sparse else None, markersize=3.5)
        if name == "learning rate" and all(v > 0 for key in groups[name] for v in series[key][1]):
            ax.set_yscale("log")
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("iteration")
    fig.suptitle(path.name, fontsize=10)
    return save_figure(fig, out)


def plot_learning_curves(
    curves: dict[str, list],
    out: str | os.PathLike,
    metric: str = "val_unseen/sr",
    plateaus: dict | None = None,
    title: str | None = None,
) -> Path:
    """One validation metric of several runs, against iterations (left) and training minutes (right).

    ``curves``: label -> ``qad.train.curves.learning_curve`` points; ``plateaus``: label -> its ``Plateau``, drawn
    as a star (filled where the plateau was reached, hollow where the run stopped before it)."""
    fig = figure(10.0, 3.6)
    by_iter, by_time = fig.subplots(1, 2, sharey=True)
    for n, (label, curve) in enumerate(curves.items()):
        points = [p for p in curve if metric in p.values]
        if not points:
            raise DataError(label, f"no validation logged {metric}")
        colour = f"C{n}"
        ys = [p.values[metric] for p in points]
        by_iter.plot([p.iter for p in points], ys, marker="o", markersize=3, lw=1.4, color=colour, label=label)
        by_time.plot([p.seconds / 60 for p in points], ys, marker="o", markersize=3, lw=1.4, color=colour, label=label)
        top = (plateaus or {}).get(label)
        if top is not None and metric in top.values:
            face = colour if top.reached else "white"
            for ax, x in ((by_iter, top.iter), (by_time, top.seconds / 60)):
                ax.plot([x], [top.values[metric]], marker="*", markersize=13, color=colour, markerfacecolor=face)
    by_iter.set_xlabel("iteration")
    by_time.set_xlabel("training minutes")
    by_iter.set_ylabel(metric)
    for ax in (by_iter, by_time):
        ax.grid(True, alpha=0.3)
    by_iter.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or f"{metric} (star: best; filled where its plateau was reached)", fontsize=10)
    return save_figure(fig, out)
