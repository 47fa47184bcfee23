"""Teacher–student query alignment: cosine-similarity matrices and a shared PCA of the query slots.

Queries come as ``{"local": [K, d], "global": [K, d]}`` per model (numpy arrays or anything
``np.asarray`` takes, e.g. CPU tensors). Several checkpoints are given as ``stages``:
``{stage name: (teacher, student)}``; each stage is a row of the picture.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import figure, save_figure

BRANCHES = ("local", "global")
TEACHER_COLOR = "#1f77b4"
STUDENT_COLOR = "#ff7f0e"


def _stages(teacher, student, stages) -> list[tuple[str, dict, dict]]:
    if stages is None:
        if teacher is None or student is None:
            raise ValueError("give teacher and student, or stages={name: (teacher, student)}")
        stages = {"": (teacher, student)}
    elif teacher is not None or student is not None:
        raise ValueError("give either teacher/student or stages, not both")
    if not stages:
        raise ValueError("stages is empty")
    return [(name, t, s) for name, (t, s) in stages.items()]


def _branches(stages: list[tuple[str, dict, dict]]) -> list[str]:
    """The branches present in every model of every stage, local first."""
    keys = set(BRANCHES)
    for _, t, s in stages:
        keys &= set(t) & set(s)
    found = [b for b in BRANCHES if b in keys]
    if not found:
        raise ValueError(f"the queries share none of the branches {BRANCHES}")
    return found


def _pair(stage: str, branch: str, teacher: dict, student: dict) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(teacher[branch], dtype=np.float64)
    s = np.asarray(student[branch], dtype=np.float64)
    if t.ndim != 2 or t.shape != s.shape:
        where = f"stage {stage!r} " if stage else ""
        raise ValueError(f"{where}{branch} queries must both be [K, d]; got teacher {t.shape}, student {s.shape}")
    return t, s


def cosine_matrix(teacher: np.ndarray, student: np.ndarray) -> np.ndarray:
    """``S[i, j] = cos(teacher[i], student[j])`` for ``[K, d]`` inputs; returns ``[K, K]``."""

    def unit(x):
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    return unit(teacher) @ unit(student).T


def _row_label(ax, stage: str):
    if stage:
        ax.set_ylabel(f"{stage}\n" + (ax.get_ylabel() or ""), fontsize=9)


def plot_query_similarity(
    teacher: dict | None,
    student: dict | None,
    out: str | os.PathLike,
    stages: dict | None = None,
    title: str | None = None,
) -> Path:
    """Teacher-vs-student cosine similarity ``[K, K]`` per branch, side by side (rows = stages).

    All panels share one colour scale ([-1, 1]) and one colour bar; each panel's title gives the
    mean of its diagonal (same-index alignment).
    """
    rows = _stages(teacher, student, stages)
    branches = _branches(rows)
    fig = figure(3.6 * len(branches) + 1.0, 3.4 * len(rows))
    axes = fig.subplots(len(rows), len(branches), squeeze=False)
    image = None
    for r, (stage, t_q, s_q) in enumerate(rows):
        for c, branch in enumerate(branches):
            sim = cosine_matrix(*_pair(stage, branch, t_q, s_q))
            ax = axes[r, c]
            image = ax.imshow(sim, cmap="RdBu_r", vmin=-1.0, vmax=1.0, interpolation="nearest")
            ax.set_title(f"{branch} (K={sim.shape[0]}): mean diag {np.mean(np.diag(sim)):.3f}", fontsize=9)
            ax.set_xlabel("student slot", fontsize=8)
            ax.set_ylabel("teacher slot", fontsize=8)
            ax.tick_params(labelsize=7)
            if c == 0:
                _row_label(ax, stage)
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.85, label="cosine similarity")
    fig.suptitle(title or "Teacher–student query similarity", fontsize=11)
    return save_figure(fig, out)


def pca_2d(x: np.ndarray) -> np.ndarray:
    """The top two principal directions of ``x [M, d]`` (rows centred), via SVD; returns ``[d, 2]``."""
    centred = x - x.mean(axis=0, keepdims=True)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    basis = np.zeros((x.shape[1], 2))
    basis[:, : min(2, vt.shape[0])] = vt[:2].T
    return basis


def plot_query_pca(
    teacher: dict | None,
    student: dict | None,
    out: str | os.PathLike,
    stages: dict | None = None,
    title: str | None = None,
) -> Path:
    """Teacher (circles) and student (crosses) query slots in 2-D PCA, same-index pairs linked.

    One column per branch, one row per stage. The PCA of a branch is fitted on the teacher and
    student slots of all stages together, so rows share one space and axis range; each title gives
    the mean cosine of the same-index pairs.
    """
    rows = _stages(teacher, student, stages)
    branches = _branches(rows)
    fig = figure(4.2 * len(branches), 3.8 * len(rows))
    axes = fig.subplots(len(rows), len(branches), squeeze=False)
    for c, branch in enumerate(branches):
        pairs = [_pair(stage, branch, t_q, s_q) for stage, t_q, s_q in rows]
        stacked = np.concatenate([np.concatenate(p) for p in pairs])
        mean = stacked.mean(axis=0, keepdims=True)
        basis = pca_2d(stacked)
        projected = [((t - mean) @ basis, (s - mean) @ basis) for t, s in pairs]
        every = np.concatenate([np.concatenate(p) for p in projected])
        lo, hi = every.min(axis=0), every.max(axis=0)
        pad = 0.08 * np.maximum(hi - lo, 1e-9)
        for r, ((stage, _, _), (t, s), (t2, s2)) in enumerate(zip(rows, pairs, projected)):
            ax = axes[r, c]
            for a, b in zip(t2, s2):
                ax.plot([a[0], b[0]], [a[1], b[1]], color="#9a9a9a", lw=0.7, zorder=1)
            ax.scatter(t2[:, 0], t2[:, 1], marker="o", s=22, color=TEACHER_COLOR, label="teacher", zorder=2)
            ax.scatter(s2[:, 0], s2[:, 1], marker="x", s=26, color=STUDENT_COLOR, label="student", zorder=3)
            pair_cos = float(np.mean(np.diag(cosine_matrix(t, s))))
            ax.set_title(f"{branch} (K={t.shape[0]}): mean pair cos {pair_cos:.3f}", fontsize=9)
            ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
            ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
            ax.set_xlabel("PC 1", fontsize=8)
            ax.set_ylabel("PC 2", fontsize=8)
            ax.tick_params(labelsize=7)
            if c == 0:
                _row_label(ax, stage)
            if r == 0 and c == 0:
                ax.legend(fontsize=8, loc="best")
    fig.suptitle(title or "Teacher–student query PCA", fontsize=11)
    return save_figure(fig, out)
