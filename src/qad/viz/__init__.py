"""Pictures of runs: trajectories, query alignment, trade-off and training curves, and the run report.

Every plotting function builds a :class:`matplotlib.figure.Figure` directly (no pyplot, so no GUI
backend and no global state; raster output goes through Agg), writes it atomically to ``out`` in the
format its suffix names (``.png``, ``.svg`` or ``.pdf``) and returns the path written.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

from ..errors import ConfigError
from ..paths import atomic_write_bytes

FORMATS = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
DPI = 120


def figure(width: float, height: float):
    """A new headless figure of ``width`` x ``height`` inches, with constrained layout. Text is never math: an id,
    label or file name holding ``$`` (``$\\frac$``) is drawn as written, not parsed by matplotlib's mathtext."""
    import matplotlib
    from matplotlib.figure import Figure

    matplotlib.rcParams["text.parse_math"] = False
    return Figure(figsize=(width, height), dpi=DPI, layout="constrained")


def picture_format(out: str | os.PathLike) -> str:
    """The matplotlib format named by ``out``'s suffix; ConfigError for any other suffix."""
    out = Path(out)
    fmt = FORMATS.get(out.suffix.lower())
    if fmt is None:
        raise ConfigError(
            f"{out}: unsupported picture format {out.suffix or '(none)'!r}; use one of {', '.join(FORMATS)}"
        )
    return fmt


def save_figure(fig, out: str | os.PathLike) -> Path:
    """Write ``fig`` to ``out`` (format from the suffix), atomically; returns the path."""
    out = Path(out)
    fmt = picture_format(out)
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=DPI, facecolor="white")
    atomic_write_bytes(out, buf.getvalue())
    return out


from .charts import load_rows, plot_curves, plot_tradeoff  # noqa: E402
from .queries import plot_query_pca, plot_query_similarity  # noqa: E402
from .report import Section, write_report  # noqa: E402
from .trajectory import floor_assignment, plot_trajectory  # noqa: E402

__all__ = [
    "FORMATS",
    "Section",
    "figure",
    "floor_assignment",
    "load_rows",
    "picture_format",
    "plot_curves",
    "plot_query_pca",
    "plot_query_similarity",
    "plot_tradeoff",
    "plot_trajectory",
    "save_figure",
    "write_report",
]
