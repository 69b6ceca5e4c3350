"""Issue-15 figures: rows with bootstrap intervals, and the episode a shield saved."""

from __future__ import annotations

import copy

import numpy as np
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


def test_the_episode_whose_shield_overrode_before_the_crash_is_preferred(tmp_path):
    # Route c: the baseline crashed at tick 30 too, the shield never overrode (it drove
    # differently); route a's shield overrode from tick 20, within 20 ticks of the crash.
    own = copy.deepcopy(RESULTS["rows"])
    rows = {
        "baseline": [_rec("c", 0, 40.0, 0.1, crash_tick=30), *own["baseline"]],
        "baseline_shield": [_rec("c", 0, 60.0, 0.1, risk=[0.1] * 40), *own["baseline_shield"]],
    }
    assert figures.avoided_collision({"rows": rows})[1]["route"] == "c"  # the first, without
    row, rec, twin = figures.avoided_collision({"rows": rows}, horizon_ticks=20)
    assert rec["route"] == twin["route"] == "a"
    assert figures.avoided_collision({"rows": rows}, horizon_ticks=5)[1]["route"] == "a"
    rows["baseline_shield"][1]["shield"]["intervals"] = [[0, 5]]  # long before the crash
    assert figures.avoided_collision({"rows": rows}, horizon_ticks=20)[1]["route"] == "c"


def test_the_shield_episode_with_frame_strips(tmp_path):
    assert figures.frame_ticks(29, 6, 20.0) == [0, 6, 12, 17, 23, 29]
    assert figures.frame_ticks(100, 3, 20.0, before_s=1.0) == [80, 90, 100]
    rng = np.random.default_rng(0)
    frames = {  # the baseline ended at its crash (tick 30: 6 frames), the shielded ran on
        "baseline": rng.integers(0, 255, (6, 16, 16, 3), dtype=np.uint8),
        "shielded": rng.integers(0, 255, (8, 16, 16, 3), dtype=np.uint8),
    }
    path = figures.plot_shield_episode(
        RESULTS, tmp_path / "frames.png", frames=frames, frame_stride=5, threshold=0.5
    )
    plain = figures.plot_shield_episode(RESULTS, tmp_path / "plain.png")
    assert path.is_file() and plain.is_file()
    import matplotlib.image as mpimg

    # the frames make the figure taller than the trace alone
    assert mpimg.imread(path).shape[0] > 1.5 * mpimg.imread(plain).shape[0]


def test_rows_ci_of_every_stack(tmp_path):
    path = figures.plot_stacks_ci({"TF++": RESULTS, "SB3": RESULTS}, tmp_path / "stacks.png")
    assert path.is_file() and path.stat().st_size > 0
    with pytest.raises(ValueError, match="at least one"):
        figures.plot_stacks_ci({}, tmp_path / "none.png")


def test_a_crash_after_a_whole_horizon_is_preferred():
    own = copy.deepcopy(RESULTS["rows"])  # route a: crash at tick 30, overrides from 20
    rows = {
        "baseline": [_rec("d", 0, 40.0, 0.1, crash_tick=8), *own["baseline"]],
        "baseline_shield": [
            _rec("d", 0, 60.0, 0.1, risk=[0.9] * 40, intervals=[(2, 10)]),
            *own["baseline_shield"],
        ],
    }
    assert figures.avoided_collision({"rows": rows}, horizon_ticks=5)[1]["route"] == "d"
    assert figures.avoided_collision({"rows": rows}, horizon_ticks=20)[1]["route"] == "a"
