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
    keys = [k for k in NAV_KEYS + GROUNDING_KEYS if all(k in e for e in a) and all(k in e for e in b)]
    values = {k: (np.array([e[k] for e in a], dtype=float), np.array([e[k] for e in b], dtype=float)) for k in keys}
    sums = {k: np.bincount(group_of, weights=va - vb, minlength=len(names)) for k, (va, vb) in values.items()}
    boots = _bootstrap(sums, counts, resamples, np.random.default_rng(seed))
    tail = (1.0 - level) / 2.0
    result: dict = {"num_episodes": len(a), "num_groups": len(names), "resamples": resamples}
    for key in keys:
        scale = 100.0 if key in RATE_KEYS else 1.0
        va, vb = values[key]
        lo, hi = np.quantile(boots[key], [tail, 1.0 - tail])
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


DRAWS_AT_ONCE = 1 << 24  # resampled group indices held in memory at a time (128 MB)


def _bootstrap(sums: dict, counts: np.ndarray, resamples: int, rng) -> dict:
    """Per key, the mean difference in each of ``resamples`` resamples of the groups (``sums``: a key's difference
    summed per group; ``counts``: episodes per group), drawn in blocks of at most ``DRAWS_AT_ONCE`` indices."""
    rows = max(1, DRAWS_AT_ONCE // len(counts))
    parts: dict = {k: [] for k in sums}
    for start in range(0, resamples, rows):
        draws = rng.integers(0, len(counts), size=(min(rows, resamples - start), len(counts)))
        draw_counts = counts[draws].sum(1)
        for k, s in sums.items():
            parts[k].append(s[draws].sum(1) / draw_counts)
    return {k: np.concatenate(p) for k, p in parts.items()}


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
