"""Top-down trajectory pictures over a scan's navigation graph, one panel per floor."""

from __future__ import annotations

import math
import os
import textwrap
from pathlib import Path

import numpy as np

from ..data.graph import ScanGraph
from ..eval.metrics import SUCCESS_DISTANCE, path_length
from . import figure, save_figure

FLOOR_GAP = 1.8  # metres between z levels that starts a new floor
LEVEL_STEP = 0.3  # consecutive sorted z closer than this form one level
LEVEL_MIN_SHARE = 0.05  # a level holding fewer viewpoints than this share is a stair, not a floor

REFERENCE_COLOR = "#2ca02c"
PATH_COLORS = ("#1f77b4", "#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
GRAPH_COLOR = "#c8c8c8"


def floor_assignment(z: np.ndarray, gap: float = FLOOR_GAP) -> np.ndarray:
    """Floor index (0 = lowest) of each viewpoint from its height ``z [N]``; returns ``[N]`` int.

    Sorted heights are cut into levels wherever consecutive values differ by more than
    ``LEVEL_STEP``. Levels that hold at least ``LEVEL_MIN_SHARE`` of the viewpoints (and two) are
    floor levels; stair viewpoints between them do not count, so that a staircase does not chain
    floors together. Among the sorted floor levels a gap of more than ``gap`` metres starts a new
    floor; a viewpoint farther than ``gap`` from every floor level becomes a level of its own. Each
    viewpoint then belongs to the floor of its nearest level.
    """
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    if z.size == 0:
        return np.zeros(0, dtype=np.int64)
    zs = np.sort(z)
    runs = np.split(zs, np.flatnonzero(np.diff(zs) > LEVEL_STEP) + 1)
    min_count = max(2, math.ceil(LEVEL_MIN_SHARE * z.size))
    levels = [float(np.median(r)) for r in runs if r.size >= min_count]
    for run in runs:
        far = run if not levels else run[np.min(np.abs(run[:, None] - np.asarray(levels)[None]), axis=1) > gap]
        if far.size:
            levels.append(float(np.median(far)))
    level_z = np.sort(np.asarray(levels))
    level_floor = np.concatenate([[0], np.cumsum(np.diff(level_z) > gap)])
    nearest = np.argmin(np.abs(z[:, None] - level_z[None]), axis=1)
    return level_floor[nearest].astype(np.int64)


def _dedup(path: list[str]) -> list[str]:
    """The path without consecutive repeats (a trajectory repeats a viewpoint while it turns)."""
    return [vp for k, vp in enumerate(path) if k == 0 or vp != path[k - 1]]


def _draw_route(
    ax,
    xy: np.ndarray,
    floor_of: np.ndarray,
    idx: list[int],
    floor: int,
    color: str,
    width: float,
    alpha: float,
    arrows: bool,
    z: int,
    labelled: set,
):
    """Draw the part of one route on ``floor``: its segments there solid with arrow heads at their
    midpoints, segments to or from another floor dashed, their end on this floor labelled with the
    other floor once per panel (``labelled`` holds the (node, floor) labels already drawn)."""
    for a, b in zip(idx, idx[1:]):
        fa, fb = floor_of[a], floor_of[b]
        if floor not in (fa, fb):
            continue
        p, q = xy[a], xy[b]
        crossing = fa != fb
        ax.plot(
            [p[0], q[0]],
            [p[1], q[1]],
            color=color,
            lw=width,
            alpha=alpha,
            zorder=z,
            ls="--" if crossing else "-",
            solid_capstyle="round",
        )
        if crossing:
            other, node, here = (fb, a, p) if fa == floor else (fa, b, q)
            if (node, other) in labelled:
                continue
            labelled.add((node, other))
            ax.annotate(
                f"{'to' if fa == floor else 'from'} floor {other + 1}",
                here,
                xytext=(6, -10),
                textcoords="offset points",
                fontsize=7,
                color=color,
                zorder=z + 1,
            )
        elif arrows and np.linalg.norm(q - p) > 1e-6:
            mid, step = (p + q) / 2, (q - p) * 0.05
            ax.annotate(
                "",
                xy=mid + step,
                xytext=mid - step,
                zorder=z + 1,
                arrowprops=dict(arrowstyle="-|>", color=color, lw=width * 0.8, mutation_scale=13, shrinkA=0, shrinkB=0),
            )


def plot_trajectory(
    graph: ScanGraph,
    paths: dict[str, list[str]],
    out: str | os.PathLike,
    reference: list[str] | None = None,
    instruction: str | None = None,
    goals: list[str] | None = None,
    title: str | None = None,
    all_floors: bool = False,
    success_radius: float | None = SUCCESS_DISTANCE,
) -> Path:
    """Draw :func:`trajectory_figure` and write it to ``out`` (format from the suffix); returns the path."""
    from . import picture_format

    picture_format(out)
    fig = trajectory_figure(
        graph,
        paths,
        reference=reference,
        instruction=instruction,
        goals=goals,
        title=title,
        all_floors=all_floors,
        success_radius=success_radius,
    )
    return save_figure(fig, out)


def trajectory_figure(
    graph: ScanGraph,
    paths: dict[str, list[str]],
    reference: list[str] | None = None,
    instruction: str | None = None,
    goals: list[str] | None = None,
    title: str | None = None,
    all_floors: bool = False,
    success_radius: float | None = SUCCESS_DISTANCE,
):
    """Top-down view of ``graph`` (x, y of ``graph.positions``) with routes drawn over it.

    ``paths`` maps a name to a viewpoint route (consecutive repeats are dropped), ``reference`` is the
    ground-truth route, ``goals`` default to the reference's end. Each floor (see
    :func:`floor_assignment`) gets a panel; only floors a route or goal touches are shown unless
    ``all_floors``. The start is a black triangle, each route's stop a square in its colour, goals gold
    stars inside a dashed circle of ``success_radius`` metres (None: no circle, for goal-set tasks such
    as REVERIE); the legend gives each route's length and its final distance to the nearest goal.
    ``instruction`` is wrapped below the panels.
    """
    routes = {name: _dedup(list(p)) for name, p in paths.items()}
    if reference is not None:
        reference = _dedup(list(reference))
    goals = list(goals) if goals is not None else ([reference[-1]] if reference else [])
    named = [("ground truth", reference)] if reference else []
    named += list(routes.items())
    _check_routes(graph, named, goals)

    xy = graph.positions[:, :2]
    floor_of = floor_assignment(graph.positions[:, 2])
    touched = {int(floor_of[graph.idx(vp)]) for _, route in named + [("goals", goals)] for vp in route}
    floors = sorted(set(floor_of.tolist())) if all_floors or not touched else sorted(touched)

    goal_idx = [graph.idx(g) for g in goals]
    ref_idx = [graph.idx(v) for v in reference] if reference else []
    route_idx = {name: [graph.idx(v) for v in route] for name, route in routes.items()}
    limits = _panel_limits(xy, floor_of, floors, goal_idx, [ref_idx, *route_idx.values()], success_radius)
    ratios = [float(np.clip((hi[0] - lo[0]) / (hi[1] - lo[1]), 0.4, 2.5)) for lo, hi in limits]
    panel_h = 5.0
    n_handles = len(named) + 1 + bool(goal_idx)
    width = max(6.0, panel_h * sum(ratios) + 0.8)
    caption = textwrap.fill(instruction.strip(), int(12 * width)) if instruction else ""
    info_h = _info_height(math.ceil(n_handles / 3), caption)
    fig = figure(width, panel_h + 0.5 + info_h)
    grid = fig.add_gridspec(2, len(floors), width_ratios=ratios, height_ratios=[panel_h, info_h])
    axes = [fig.add_subplot(grid[0, k]) for k in range(len(floors))]
    info = fig.add_subplot(grid[1, :])
    info.axis("off")

    shift = 0.08  # metres between overlapping routes, along the diagonal
    offsets = {name: (k - (len(routes) - 1) / 2) * shift / math.sqrt(2) for k, name in enumerate(routes)}
    start_idx = [graph.idx(vp) for vp in {route[0] for _, route in named}]
    for ax, f, (lo, hi) in zip(axes, floors, limits):
        on = _draw_floor_graph(ax, graph, xy, floor_of, f, goal_idx, success_radius)
        _draw_floor_routes(ax, xy, floor_of, f, ref_idx, route_idx, offsets, start_idx)
        _style_panel(ax, graph, f, on, lo, hi)

    handles = _legend_handles(graph, reference, routes, goal_idx, success_radius)
    fig.suptitle(title or f"scan {graph.scan}", fontsize=11)
    _fit_legend_and_caption(fig, grid, info, handles, instruction.strip() if instruction else "", panel_h)
    return fig


def _check_routes(graph: ScanGraph, named: list, goals: list[str]) -> None:
    """ValueError when a route of ``named`` (name, route) is empty or a viewpoint of it or of ``goals`` is not in
    ``graph``."""
    for name, route in named + [("goals", goals)]:
        if name != "goals" and not route:
            raise ValueError(f"route {name!r} is empty")
        for vp in route:
            if vp not in graph:
                raise ValueError(f"route {name!r}: viewpoint {vp} is not in scan {graph.scan}")


def _panel_limits(xy, floor_of, floors, goal_idx, ridxs, success_radius) -> list:
    """Each panel's (lo, hi) corners: its floor, the routes' segments touching it and its goal circles, 1 m
    around."""
    limits = []
    for f in floors:
        pts = [xy[floor_of == f]]
        pts += [xy[g] + np.array([[-1, -1], [1, 1]]) * (success_radius or 0.0) for g in goal_idx if floor_of[g] == f]
        for ridx in ridxs:
            pts += [xy[[a, b]] for a, b in zip(ridx, ridx[1:]) if f in (floor_of[a], floor_of[b])]
        panel = np.concatenate(pts)
        limits.append((panel.min(axis=0) - 1.0, panel.max(axis=0) + 1.0))
    return limits


def _draw_floor_graph(ax, graph: ScanGraph, xy, floor_of, f: int, goal_idx, success_radius) -> np.ndarray:
    """The graph's edges and viewpoints on floor ``f`` in grey, its goals as stars in their circles; returns the
    floor's viewpoint indices."""
    on = np.flatnonzero(floor_of == f)
    on_set = set(on.tolist())
    segs = [(xy[i], xy[j]) for i in on for j in graph.adjacency[i] if i < j or j not in on_set]
    if segs:
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors=GRAPH_COLOR, linewidths=0.8, zorder=1))
    ax.scatter(xy[on, 0], xy[on, 1], s=9, color=GRAPH_COLOR, zorder=2, linewidths=0)
    for g in goal_idx:
        if floor_of[g] == f:
            if success_radius:
                ax.add_patch(_circle(xy[g], success_radius))
            ax.scatter(*xy[g], marker="*", s=260, color="gold", edgecolors="black", linewidths=0.8, zorder=9)
    return on


def _draw_floor_routes(ax, xy, floor_of, f: int, ref_idx, route_idx: dict, offsets: dict, start_idx) -> None:
    """The reference and every route on floor ``f`` (each route shifted by its offset, its stop a square), and the
    starts as black triangles."""
    labelled: set[tuple[int, int]] = set()
    if ref_idx:
        _draw_route(ax, xy, floor_of, ref_idx, f, REFERENCE_COLOR, 6.0, 0.35, False, 3, labelled)
    for k, (name, ridx) in enumerate(route_idx.items()):
        color = PATH_COLORS[k % len(PATH_COLORS)]
        _draw_route(ax, xy + offsets[name], floor_of, ridx, f, color, 1.8, 0.95, True, 5 + k, labelled)
        if floor_of[ridx[-1]] == f:
            ax.scatter(
                *(xy[ridx[-1]] + offsets[name]),
                marker="s",
                s=55,
                color=color,
                edgecolors="black",
                linewidths=0.6,
                zorder=8,
            )
    for i in start_idx:
        if floor_of[i] == f:
            ax.scatter(*xy[i], marker="^", s=120, color="black", zorder=10)


def _style_panel(ax, graph: ScanGraph, f: int, on: np.ndarray, lo, hi) -> None:
    """Limits, equal aspect, the floor's title (its median height) and the axis labels of one panel."""
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(f"floor {f + 1} (z ≈ {np.median(graph.positions[on, 2]):.1f} m)", fontsize=9)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)


def _legend_handles(graph: ScanGraph, reference, routes: dict, goal_idx, success_radius) -> list:
    """The legend: the reference and each route with its length and final distance to the nearest goal, the
    start, the goal."""
    from matplotlib.lines import Line2D

    def label(name, route):
        text = f"{name}: {path_length(graph, route):.1f} m"
        if goal_idx:
            ne = min(graph.dist[graph.idx(route[-1]), g] for g in goal_idx)
            text += f", stops {ne:.1f} m from goal" if np.isfinite(ne) else ", goal unreachable"
        return text

    handles = []
    if reference:
        handles.append(Line2D([], [], color=REFERENCE_COLOR, lw=6, alpha=0.35, label=label("ground truth", reference)))
    for k, (name, route) in enumerate(routes.items()):
        handles.append(
            Line2D(
                [],
                [],
                color=PATH_COLORS[k % len(PATH_COLORS)],
                lw=1.8,
                marker="s",
                markeredgecolor="black",
                label=label(name, route),
            )
        )
    handles.append(Line2D([], [], ls="", marker="^", color="black", markersize=8, label="start"))
    if goal_idx:
        handles.append(
            Line2D(
                [],
                [],
                ls="",
                marker="*",
                color="gold",
                markeredgecolor="black",
                markersize=13,
                label=f"goal ({success_radius:g} m circle)" if success_radius else "goal",
            )
        )
    return handles


def _info_height(rows: int, caption: str) -> float:
    """Inches below the panels for ``rows`` legend rows and the wrapped ``caption``."""
    return 0.25 + 0.27 * rows + 0.19 * (caption.count("\n") + 1 if caption else 0)


MARGIN = 0.15  # inches kept free on each side of the legend and the caption


def _fit_legend_and_caption(fig, grid, info, handles, instruction: str, panel_h: float) -> None:
    """Place the legend (at the top of the ``info`` axes) and the instruction (below it) inside the figure:
    measured with the renderer, the legend loses columns until it fits the figure's width (the figure
    widens when one column is still too wide), the instruction is re-wrapped until every line fits, and the
    figure's height follows the legend's rows and the caption's lines."""
    if not hasattr(fig.canvas, "get_renderer"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    renderer = fig.canvas.get_renderer()
    width = fig.get_figwidth()
    ncol = min(3, len(handles))
    chars = max(20, int(12 * width))
    caption_artist = legend = None
    for _ in range(12):
        caption = textwrap.fill(instruction, chars) if instruction else ""
        if legend is not None:
            legend.remove()
        if caption_artist is not None:
            caption_artist.remove()
        legend = info.legend(handles=handles, loc="upper center", ncol=ncol, fontsize=8, frameon=False)
        caption_artist = (
            info.text(0.5, 0.0, caption, transform=info.transAxes, ha="center", va="bottom", fontsize=9, style="italic")
            if caption
            else None
        )
        info_h = _info_height(math.ceil(len(handles) / ncol), caption)
        fig.set_size_inches(width, panel_h + 0.5 + info_h)
        grid.set_height_ratios([panel_h, info_h])
        avail = width - 2 * MARGIN  # sizes (not places) are measured: no layout pass with an oversized legend
        legend_w = legend.get_window_extent(renderer).width / fig.dpi
        caption_w = caption_artist.get_window_extent(renderer).width / fig.dpi if caption_artist else 0.0
        if legend_w > avail and ncol > 1:
            ncol -= 1
        elif legend_w > avail:
            width = legend_w + 2 * MARGIN + 0.05
        elif caption_w > avail and chars > 20:
            chars = max(20, int(chars * avail / caption_w) - 1)
        else:
            return


def _circle(center: np.ndarray, radius: float):
    from matplotlib.patches import Circle

    return Circle(tuple(center), radius, fill=False, ls="--", lw=1.0, ec="goldenrod", zorder=4)
