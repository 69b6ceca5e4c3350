"""Issue-15 figures: rows with bootstrap intervals, and the episode a shield saved."""

from __future__ import annotations

import pytest

from vlaad_plugin.closedloop import figures
from vlaad_plugin.closedloop.stats import bootstrap_ratio_ci


def _rec(route, seed, ds, km, crash_tick=None, risk=None, intervals=()):
    rec = {
        "route": route,
        "seed": seed,
        "driving_score": ds,
        "km": km,
        "ticks": 40,
        "outcome": "collision" if crash_tick else "timeout",
        "infractions": [{"type": "vehicle", "tick": crash_tick}] if crash_tick else [],
    }
    if risk is not None:
        rec["risk"] = risk
        rec["shield"] = {"ticks": 40, "interventions": 0, "intervals": [list(i) for i in intervals]}
    return rec


RESULTS = {
    "rows": {
        "baseline": [_rec("a", 0, 40.0, 0.1, crash_tick=30), _rec("b", 0, 80.0, 0.2)],
        "baseline_shield": [
            _rec("a", 0, 60.0, 0.1, risk=[0.1] * 20 + [0.8] * 20, intervals=[(20, 40)]),
            _rec("b", 0, 80.0, 0.2, risk=[0.1] * 40),
        ],
    }
}


def test_row_intervals_and_ratio_bootstrap():
    s = figures.row_intervals(RESULTS["rows"]["baseline"])
    assert s["ds"] == 60.0 and s["ds_ci95"][0] <= 60.0 <= s["ds_ci95"][1]
    assert s["col_per_km"] == pytest.approx(1 / 0.3)
    lo, hi = s["col_per_km_ci95"]
    assert 0.0 <= lo <= s["col_per_km"] <= hi <= 10.0
    assert bootstrap_ratio_ci([2, 2], [1, 1]) == [2.0, 2.0]
    with pytest.raises(ValueError, match="matching"):
        bootstrap_ratio_ci([1], [1, 2])


def test_the_avoided_collision_episode_is_found_and_plotted(tmp_path):
    row, rec, twin = figures.avoided_collision(RESULTS)
    assert row == "baseline_shield" and rec["route"] == twin["route"] == "a"
    path = figures.plot_shield_episode(RESULTS, tmp_path / "shield.png")
    assert path.is_file() and path.stat().st_size > 0
    assert figures.plot_rows_ci(RESULTS, tmp_path / "rows.png").stat().st_size > 0
    none = {"rows": {"baseline": RESULTS["rows"]["baseline"]}}
    assert figures.avoided_collision(none) is None
    assert figures.plot_shield_episode(none, tmp_path / "none.png") is None
