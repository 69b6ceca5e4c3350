"""The paper's significance test: one-sided Wilcoxon signed-rank, route-paired on mean DS.

For two configurations A and B evaluated on the same routes and seeds, each route contributes one
pair (mean DS of A over seeds, mean DS of B over seeds) and the test is "A > B". ``W`` is the sum
of the ranks of the positive differences (routes where A is better), as the paper reports it
(W = 162 with n = 20 routes). Zero differences are dropped (Wilcoxon's rule, scipy's default
``zero_method="wilcox"``), so ``n_nonzero`` pairs carry the test; when every difference is zero
there is nothing to test: W = 0 and p = 1.

The p-value says how it was computed, in ``method``:

- ``"exact"`` (``n_nonzero <= EXACT_MAX_N``): the exact null distribution of W over the
  ``2 ** n_nonzero`` equally likely sign patterns, counted by dynamic programming over the
  (mid-)ranks, so it stays exact when absolute differences tie (where scipy's exact table does
  not apply);
- ``"normal approximation"`` (larger samples): scipy's asymptotic form (``method="asymptotic",
  correction=True``): the tie-corrected variance and a continuity correction of 0.5.

Beside the test, ``ci95`` is a percentile bootstrap 95 % interval of the mean difference ΔDS over
routes (`BOOTSTRAP_RESAMPLES` resamples of the routes with replacement, seed `BOOTSTRAP_SEED`),
and `ties` lists the routes and episodes on which every row scored the same (they cannot
discriminate, and a table should say how many there were).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "EXACT_MAX_N",
    "bootstrap_mean_ci",
    "bootstrap_ratio_ci",
    "compare_rows",
    "route_means",
    "signed_rank_sf",
    "ties",
    "wilcoxon_greater",
]

EXACT_MAX_N = 50  # non-zero pairs up to which the exact null distribution is used (as scipy)
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


def route_means(
    records: Sequence[Mapping[str, Any]], key: str = "driving_score"
) -> dict[str, float]:
    """``{route: mean of key over that route's seeds}``."""
    by_route: dict[str, list[float]] = {}
    for r in records:
        by_route.setdefault(str(r["route"]), []).append(float(r[key]))
    return {k: float(np.mean(v)) for k, v in sorted(by_route.items())}


def signed_rank_sf(abs_diff: Sequence[float], w: float) -> float:
    """Exact ``P(W+ >= w)`` under the null, for the non-zero absolute differences ``abs_diff``.

    Each of the ``2 ** n`` sign patterns is equally likely; W+ is the sum of the (mid-)ranks of
    the positive ones. Mid-ranks are multiples of 1/2, so the distribution of twice W+ is counted
    over integers (``n (n + 1)`` values at most) without enumerating the patterns.
    """
    from scipy.stats import rankdata

    doubled = np.rint(2.0 * rankdata(np.abs(np.asarray(abs_diff, dtype=np.float64)))).astype(int)
    counts = np.zeros(int(doubled.sum()) + 1, dtype=np.float64)  # exact integers below 2 ** 53
    counts[0] = 1.0
    for r in doubled:
        counts[r:] = counts[r:] + counts[: counts.size - r].copy()
    threshold = int(math.ceil(2.0 * w - 1e-9))
    return float(counts[max(threshold, 0) :].sum() / counts.sum())


def _normal_sf(abs_diff: np.ndarray, w: float) -> float:
    """scipy's one-sided ``method="asymptotic", correction=True`` p (tie-corrected variance)."""
    from scipy.stats import rankdata

    n = abs_diff.size
    _, t = np.unique(rankdata(abs_diff), return_counts=True)
    variance = (n * (n + 1.0) * (2.0 * n + 1.0) - float(np.sum(t**3 - t)) / 2.0) / 24.0
    z = (w - n * (n + 1.0) / 4.0 - 0.5) / math.sqrt(variance)
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def wilcoxon_greater(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """One-sided Wilcoxon signed-rank test of ``a > b`` on paired samples.

    Returns:
        ``W`` (sum of ranks of positive differences), ``p``, ``method`` (``"exact"`` or
        ``"normal approximation"``, see the module docstring; ``"none (all differences zero)"``),
        ``n`` (pairs), ``n_nonzero`` (pairs that carry the test), ``mean_diff`` (mean of
        ``a - b``) and ``ci95`` (its bootstrap interval, `bootstrap_mean_ci`).
    """
    from scipy.stats import rankdata

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(
            f"expected two 1-D samples of the same length, got {a.shape} and {b.shape}"
        )
    if a.size == 0:
        raise ValueError("expected at least one pair, got none")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("expected finite values (NaN/inf in a driving score?)")
    diff = a - b
    nonzero = diff[diff != 0]
    out = {
        "n": int(a.size),
        "n_nonzero": int(nonzero.size),
        "mean_diff": float(diff.mean()),
        "ci95": bootstrap_mean_ci(diff),
        "ci95_method": (
            f"percentile bootstrap over the {a.size} pairs, {BOOTSTRAP_RESAMPLES} resamples, "
            f"seed {BOOTSTRAP_SEED}"
        ),
    }
    if nonzero.size == 0:
        return {**out, "W": 0.0, "p": 1.0, "method": "none (all differences zero)"}
    ranks = rankdata(np.abs(nonzero))
    w = float(ranks[nonzero > 0].sum())
    if nonzero.size <= EXACT_MAX_N:
        p, method = signed_rank_sf(np.abs(nonzero), w), "exact"
    else:
        p, method = _normal_sf(np.abs(nonzero), w), "normal approximation"
    return {**out, "W": w, "p": min(1.0, p), "method": method}


def bootstrap_mean_ci(
    diff: Sequence[float],
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> list[float]:
    """Percentile bootstrap interval ``[lo, hi]`` of the mean of ``diff`` (one value per route).

    Routes are resampled with replacement ``resamples`` times from a generator seeded with
    ``seed``, so the interval is reproducible from the per-route values alone.
    """
    diff = np.asarray(diff, dtype=np.float64).reshape(-1)
    if diff.size == 0:
        raise ValueError("bootstrap_mean_ci expected at least one value, got none")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected a number in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, diff.size, size=(int(resamples), diff.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return [float(lo), float(hi)]


def bootstrap_ratio_ci(
    numerator: Sequence[float],
    denominator: Sequence[float],
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> list[float]:
    """Percentile bootstrap interval of ``sum(numerator) / sum(denominator)`` over routes (one
    pair per route, resampled together; e.g. collisions and km for Col/km)."""
    num = np.asarray(numerator, dtype=np.float64).reshape(-1)
    den = np.asarray(denominator, dtype=np.float64).reshape(-1)
    if num.size == 0 or num.shape != den.shape:
        raise ValueError(
            f"expected matching non-empty per-route values, got {num.shape} {den.shape}"
        )
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, num.size, size=(int(resamples), num.size))
    total = den[idx].sum(axis=1)
    ratios = np.where(total > 0, num[idx].sum(axis=1) / np.where(total > 0, total, 1.0), np.nan)
    lo, hi = np.nanquantile(ratios, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return [float(lo), float(hi)]


def ties(
    rows: Mapping[str, Sequence[Mapping[str, Any]]], key: str = "driving_score"
) -> dict[str, list]:
    """The routes (mean over seeds) and the episodes (route, seed) on which every row scored the
    same ``key``: they add nothing to a comparison, and a report says how many there were.

    Returns:
        ``{"routes": [route, ...], "episodes": [[route, seed], ...]}`` over the routes and
        episodes every row has.
    """
    if not rows:
        return {"routes": [], "episodes": []}
    means = [route_means(records, key) for records in rows.values()]
    shared = sorted(set.intersection(*(set(m) for m in means)))
    tied_routes = [r for r in shared if len({m[r] for m in means}) == 1]
    episodes: list[dict[tuple[str, int], float]] = [
        {(str(r["route"]), int(r["seed"])): float(r[key]) for r in records}
        for records in rows.values()
    ]
    common = sorted(set.intersection(*(set(e) for e in episodes)))
    tied_episodes = [[r, s] for r, s in common if len({e[(r, s)] for e in episodes}) == 1]
    return {"routes": tied_routes, "episodes": tied_episodes}


def compare_rows(
    rows: Mapping[str, Sequence[Mapping[str, Any]]],
    pairs: Sequence[tuple[str, str]] = (
        ("finetune_vlaad_mil", "baseline"),
        ("finetune_vlaad_mil", "finetune_no_token"),
        ("finetune_no_token", "baseline"),
        ("finetune_vlaad", "baseline"),
        ("finetune_vlaad", "finetune_no_token"),
        # the diagnosis rows (compared only when a run has them)
        ("finetune_oracle", "finetune_no_token"),
        ("finetune_placebo", "finetune_no_token"),
        ("finetune_vlaad_mil", "finetune_placebo"),
        ("baseline_shield", "baseline"),
        ("baseline_oracle_shield", "baseline"),
    ),
) -> list[dict[str, Any]]:
    """Route-paired tests ``A > B`` for each ``(A, B)`` in ``pairs`` present in ``rows``.

    Only routes present in both rows are paired (normally all of them).
    """
    out = []
    for a_name, b_name in pairs:
        if a_name not in rows or b_name not in rows:
            continue
        a_means, b_means = route_means(rows[a_name]), route_means(rows[b_name])
        shared = sorted(set(a_means) & set(b_means))
        if not shared:
            raise ValueError(f"rows {a_name!r} and {b_name!r} share no route")
        res = wilcoxon_greater([a_means[r] for r in shared], [b_means[r] for r in shared])
        out.append({"a": a_name, "b": b_name, "alternative": f"{a_name} > {b_name}", **res})
    return out
