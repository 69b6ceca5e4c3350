"""The paper's significance test: one-sided Wilcoxon signed-rank, route-paired on mean DS.

For two configurations A and B evaluated on the same routes and seeds, each route contributes one
pair (mean DS of A over seeds, mean DS of B over seeds); ``scipy.stats.wilcoxon(a, b,
alternative="greater")`` tests "A > B". ``W`` is scipy's statistic for this alternative: the sum of
the ranks of the positive differences (routes where A is better), as the paper reports it
(W = 162 with n = 20 routes). Zero differences are dropped (scipy's default ``zero_method="wilcox"``);
when every difference is zero there is nothing to test: W = 0 and p = 1.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["route_means", "wilcoxon_greater", "compare_rows"]


def route_means(
    records: Sequence[Mapping[str, Any]], key: str = "driving_score"
) -> dict[str, float]:
    """``{route: mean of key over that route's seeds}``."""
    by_route: dict[str, list[float]] = {}
    for r in records:
        by_route.setdefault(str(r["route"]), []).append(float(r[key]))
    return {k: float(np.mean(v)) for k, v in sorted(by_route.items())}


def wilcoxon_greater(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """One-sided Wilcoxon signed-rank test of ``a > b`` on paired samples.

    Returns:
        ``W`` (sum of ranks of positive differences), ``p``, ``n`` (pairs), ``n_nonzero``,
        ``mean_diff`` (mean of ``a - b``), ``method`` (scipy's default ``method="auto"``: exact
        distribution for small samples without ties, normal approximation otherwise).
    """
    from scipy import stats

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
    nonzero = int(np.count_nonzero(diff))
    out = {"n": int(a.size), "n_nonzero": nonzero, "mean_diff": float(diff.mean())}
    if nonzero == 0:
        return {**out, "W": 0.0, "p": 1.0, "method": "all differences zero"}
    res = stats.wilcoxon(a, b, alternative="greater")
    return {**out, "W": float(res.statistic), "p": float(res.pvalue), "method": "scipy auto"}


def compare_rows(
    rows: Mapping[str, Sequence[Mapping[str, Any]]],
    pairs: Sequence[tuple[str, str]] = (
        ("finetune_vlaad_mil", "baseline"),
        ("finetune_vlaad_mil", "finetune_no_token"),
        ("finetune_no_token", "baseline"),
        ("finetune_vlaad", "baseline"),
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
