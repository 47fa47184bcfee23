"""Paired comparison of two agents scored on the same episodes.

One seed of two variants differs by what the variants do *and* by which episodes each happens to get
right. ``paired_comparison`` measures the first against the second: the mean per-episode difference of
every metric, a 95% bootstrap interval that resamples reference paths (the instructions of one path share
their route, so they are resampled together), and for success-type metrics the discordant episodes and
an exact sign test (McNemar) on them.

The interval is the uncertainty of the *evaluation* (which episodes the split happens to hold) for these two
trained agents; the variance between training seeds is not in it, so it does not replace more seeds.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.stats import binomtest

from ..errors import ConfigError
from .metrics import GROUNDING_KEYS, LABELS, NAV_KEYS, RATE_KEYS

BINARY_KEYS = ("sr", "osr", "rgs")


def path_groups(episodes, scored: Sequence[dict]) -> list[str]:
    """The resampling unit of each scored episode (``scored``: per-episode scores, in order): its reference path
    (``scan/path_id``; the episode itself where it has no path id)."""
    path_of = {ep.instr_id: f"{ep.scan}/{ep.path_id or ep.instr_id}" for ep in episodes}
    return [path_of[e["instr_id"]] for e in scored]


def paired_comparison(
    a: Sequence[dict],
    b: Sequence[dict],
    groups: Sequence[str] | None = None,
    resamples: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> dict:
    """Compare per-episode scores ``a`` and ``b`` (``evaluate(...)["per_episode"]`` of the same episodes,
    same order). ``groups[i]`` names episode i's resampling unit (default: each episode its own).

    Returns ``{key: {"a", "b", "diff", "lo", "hi"[, "a_only", "b_only", "p"]}, "num_episodes",
    "num_groups", "resamples"}`` with rates x100; ``diff`` = a - b and [lo, hi] its bootstrap interval.
    """
    if len(a) != len(b):
        raise ConfigError(f"paired comparison: {len(a)} against {len(b)} episodes")
    ids_a, ids_b = [e["instr_id"] for e in a], [e["instr_id"] for e in b]
    if ids_a != ids_b:
        first = next(x for x, y in zip(ids_a, ids_b) if x != y)
        raise ConfigError(f"paired comparison: the two score lists are not of the same episodes (e.g. {first})")
    if not a:
        raise ConfigError("paired comparison: no episodes")
    groups = list(ids_a) if groups is None else list(groups)
    names, group_of = np.unique(np.asarray(groups), return_inverse=True)
    counts = np.bincount(group_of, minlength=len(names)).astype(float)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(names), size=(resamples, len(names)))
    draw_counts = counts[draws].sum(1)
    tail = (1.0 - level) / 2.0
    result: dict = {"num_episodes": len(a), "num_groups": len(names), "resamples": resamples}
    for key in NAV_KEYS + GROUNDING_KEYS:
        if not all(key in e for e in a) or not all(key in e for e in b):
            continue
        scale = 100.0 if key in RATE_KEYS else 1.0
        va = np.array([e[key] for e in a], dtype=float)
        vb = np.array([e[key] for e in b], dtype=float)
        sums = np.bincount(group_of, weights=va - vb, minlength=len(names))
        boot = sums[draws].sum(1) / draw_counts
        lo, hi = np.quantile(boot, [tail, 1.0 - tail])
        row = {
            "a": scale * va.mean(),
            "b": scale * vb.mean(),
            "diff": scale * (va - vb).mean(),
            "lo": scale * lo,
            "hi": scale * hi,
        }
        if key in BINARY_KEYS:
            a_only, b_only = int(((va > 0) & (vb == 0)).sum()), int(((vb > 0) & (va == 0)).sum())
            row.update(
                a_only=a_only,
                b_only=b_only,
                p=1.0 if a_only + b_only == 0 else float(binomtest(a_only, a_only + b_only).pvalue),
            )
        result[key] = row
    return result


def format_comparison(result: dict, name_a: str = "A", name_b: str = "B") -> str:
    """A table: metric, both means, the difference and its interval, and the sign test where it applies."""
    lines = [f"{'metric':>7} {name_a[:10]:>10} {name_b[:10]:>10} {'diff':>7}  {'95% interval':>16}  sign test"]
    for key in NAV_KEYS + GROUNDING_KEYS:
        if key not in result:
            continue
        r = result[key]
        test = f"{r['a_only']} vs {r['b_only']} episodes, p={r['p']:.3g}" if "p" in r else ""
        lines.append(
            f"{LABELS[key]:>7} {r['a']:10.2f} {r['b']:10.2f} {r['diff']:+7.2f}  "
            f"[{r['lo']:+6.2f}, {r['hi']:+6.2f}]  {test}"
        )
    lines.append(
        f"{result['num_episodes']} paired episodes, {result['num_groups']} paths resampled {result['resamples']} times"
    )
    return "\n".join(lines)
