"""`closedloop.stats`: the exact / normal-approximation Wilcoxon test, the bootstrap interval of
ΔDS over routes, and the ties a comparison cannot use."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as scipy_stats

from vlaad_plugin.closedloop import stats as S


def brute_force_sf(diff: np.ndarray) -> float:
    """P(W+ >= observed) by enumerating every sign pattern of the non-zero |differences|."""
    nz = diff[diff != 0]
    ranks = scipy_stats.rankdata(np.abs(nz))
    w = ranks[nz > 0].sum()
    hits = sum(
        ranks[np.array(signs, dtype=bool)].sum() >= w - 1e-9
        for signs in itertools.product((0, 1), repeat=nz.size)
    )
    return hits / 2**nz.size


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.integers(-4, 4), min_size=1, max_size=11).map(
        lambda v: np.asarray(v, dtype=np.float64)
    )
)
def test_exact_p_equals_enumerating_every_sign_pattern_even_with_ties(diff):
    res = S.wilcoxon_greater(diff, np.zeros_like(diff))
    if res["n_nonzero"] == 0:
        assert res["p"] == 1.0 and res["W"] == 0.0
        return
    assert res["method"] == "exact"
    assert res["p"] == pytest.approx(brute_force_sf(diff), abs=1e-12)


def test_exact_p_matches_scipy_without_ties_and_normal_approximation_above_the_cutoff():
    rng = np.random.default_rng(3)
    for n in (6, 20, S.EXACT_MAX_N):
        a, b = rng.normal(size=n), rng.normal(size=n)
        res = S.wilcoxon_greater(a, b)
        ref = scipy_stats.wilcoxon(a, b, alternative="greater", method="exact")
        assert res["method"] == "exact"
        assert res["W"] == pytest.approx(float(ref.statistic))
        assert res["p"] == pytest.approx(float(ref.pvalue), rel=1e-9)
    n = S.EXACT_MAX_N + 30
    a = np.round(rng.normal(size=n) * 3) + 0.5  # ties in |a - b|
    res = S.wilcoxon_greater(a, np.zeros(n))
    ref = scipy_stats.wilcoxon(
        a, np.zeros(n), alternative="greater", method="asymptotic", correction=True
    )
    assert res["method"] == "normal approximation"
    assert res["p"] == pytest.approx(float(ref.pvalue), rel=1e-9)


def test_zero_differences_are_dropped_and_counted():
    res = S.wilcoxon_greater([5.0, 5.0, 7.0, 9.0, 4.0], [5.0, 5.0, 6.0, 6.0, 6.0])
    assert res["n"] == 5 and res["n_nonzero"] == 3
    # Non-zero differences +1, +3, -2: ranks 1, 3, 2 -> W = 4; 2 of the 8 patterns reach 4+.
    assert res["W"] == 4.0
    assert res["p"] == pytest.approx(3 / 8)


def test_bootstrap_interval_is_reproducible_brackets_the_mean_and_collapses_when_constant():
    diff = np.array([1.0, 4.0, -2.0, 8.0, 0.0, 3.0])
    ci = S.bootstrap_mean_ci(diff)
    assert ci == S.bootstrap_mean_ci(diff)  # fixed seed
    assert ci[0] < diff.mean() < ci[1]
    assert diff.min() <= ci[0] and ci[1] <= diff.max()
    assert S.bootstrap_mean_ci(np.full(5, 2.5)) == [2.5, 2.5]
    assert S.bootstrap_mean_ci(diff, seed=1) != ci
    res = S.wilcoxon_greater(diff + 10.0, np.full(6, 10.0))
    assert res["ci95"] == pytest.approx(ci)
    assert "10000 resamples" in res["ci95_method"]
    with pytest.raises(ValueError, match="at least one"):
        S.bootstrap_mean_ci([])


def _records(ds_by_route):
    return [
        {"route": r, "seed": s, "driving_score": v}
        for r, vals in ds_by_route.items()
        for s, v in enumerate(vals)
    ]


def test_ties_lists_routes_and_episodes_where_every_row_scored_the_same():
    rows = {
        "baseline": _records({"a": [100.0, 50.0], "b": [10.0, 20.0], "c": [0.0, 30.0]}),
        "finetune_no_token": _records({"a": [100.0, 50.0], "b": [20.0, 10.0], "c": [0.0, 31.0]}),
    }
    tied = S.ties(rows)
    assert tied["routes"] == ["a", "b"]  # b ties on the mean over seeds only
    assert tied["episodes"] == [["a", 0], ["a", 1], ["c", 0]]
    assert S.ties({}) == {"routes": [], "episodes": []}


def test_compare_rows_reports_the_vlaad_vs_no_token_comparison_with_an_interval():
    rows = {
        name: _records({f"r{i}": [float(i + k)] for i in range(6)})
        for k, name in enumerate(("baseline", "finetune_no_token", "finetune_vlaad"))
    }
    tests = {(t["a"], t["b"]): t for t in S.compare_rows(rows)}
    t = tests[("finetune_vlaad", "finetune_no_token")]
    assert t["n"] == 6 and t["n_nonzero"] == 6 and t["mean_diff"] == pytest.approx(1.0)
    assert t["ci95"] == [1.0, 1.0]
    assert t["p"] == pytest.approx(1 / 64) and t["method"] == "exact"
