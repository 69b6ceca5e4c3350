"""Tests for vlaad_plugin.training.streaming: hand-made traces with known mTTA, AP, false alarms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import average_precision_score, roc_auc_score

from vlaad_plugin.rates import Rates
from vlaad_plugin.training import streaming as S

HZ = 4.0
THR = 0.5


def _traces():
    """Two collision episodes, two collision-free minutes (three alarms in the first)."""
    a = np.zeros(14)
    a[6:] = 0.9  # crosses at tick 6, collision at tick 10: TTA 4 ticks = 1.0 s
    b = np.full(12, 0.1)
    b[8:] = 0.95  # fires only at the impact (tick 8): TTA 0, peak on the collision
    c = np.zeros(240)  # 60 s at 4 Hz, three separate alarms
    for t in (10, 100, 200):
        c[t : t + 3] = 0.8
    d = np.zeros(240)
    return [
        S.RiskTrace("a", a, HZ, 10, "highway", "degraded"),
        S.RiskTrace("b", b, HZ, 8, "merge", "degraded"),
        S.RiskTrace("c", c, HZ, None, "highway", "expert"),
        S.RiskTrace("d", d, HZ, None, "merge", "expert"),
    ]


def test_hand_made_traces_known_metrics():
    m = S.streaming_metrics(_traces(), THR, horizon_s=2.0)
    assert m["n_collision_events"] == 2 and m["n_collision_free"] == 2
    assert m["mtta_s"] == pytest.approx(0.5)  # (1.0 + 0) / 2
    assert m["mtta_warned_s"] == pytest.approx(1.0)
    assert m["warned_share"] == pytest.approx(0.5)
    assert m["false_alarm_onsets"] == 3
    assert m["collision_free_minutes"] == pytest.approx(2.0)
    assert m["false_alarms_per_min"] == pytest.approx(1.5)
    # peaks: a's first maximum is tick 6 (1 s before impact), b's the impact itself
    assert m["peak_within_tol"] == pytest.approx(1.0)
    # episode scores (max before impact): a 0.9, b 0.1 | c 0.8, d 0.0 -> ranking 1 0 1 0
    assert m["episode_ap"] == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)
    assert m["episode_auc"] == pytest.approx(0.75)
    # 80 % recall of 2 events needs both: the threshold is b's pre-impact max 0.1, where a
    # still warns at tick 6 (1.0 s) and b from tick 0 (2.0 s)
    assert m["recall_threshold"] == pytest.approx(0.1)
    assert m["tta_at_recall_s"] == pytest.approx(1.5)
    # windows: a's pre-impact ticks 0..9 (positives: ticks 2..9), b's 0..7 (all positive, H = 2 s)
    assert m["n_windows"] == 10 + 8 + 240 + 240
    assert m["n_positive_windows"] == 8 + 8


def test_window_metrics_match_sklearn_on_hand_made_traces():
    traces = _traces()
    labels, scores = S.scored_windows(traces, 2.0)
    m = S.streaming_metrics(traces, THR, 2.0)
    assert m["window_ap"] == pytest.approx(average_precision_score(labels, scores))
    assert m["window_auc"] == pytest.approx(roc_auc_score(labels, scores))


def test_average_precision_hand_made():
    assert S.average_precision([1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1]) == pytest.approx(5 / 6)
    assert S.average_precision([1, 1, 0], [0.9, 0.8, 0.1]) == pytest.approx(1.0)
    assert np.isnan(S.average_precision([0, 0], [0.1, 0.2]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1), st.integers(0, 5)), min_size=1, max_size=40))
def test_average_precision_matches_sklearn(pairs):
    y = np.array([p[0] for p in pairs])
    s = np.array([p[1] for p in pairs], dtype=float)  # many ties
    if y.sum() == 0:
        return
    assert S.average_precision(y, s) == pytest.approx(average_precision_score(y, s), abs=1e-12)
    # invariant under a strictly increasing transform of the scores
    assert S.average_precision(y, np.exp(s)) == pytest.approx(S.average_precision(y, s))


@settings(max_examples=80, deadline=None)
@given(
    c=st.integers(3, 60),
    data=st.data(),
    hz=st.sampled_from([4.0, 10.0, 20.0]),
)
def test_shifting_the_crossing_earlier_by_k_ticks_adds_k_over_hz(c, data, hz):
    t0 = data.draw(st.integers(1, c - 1))
    k = data.draw(st.integers(0, t0))
    low = data.draw(st.lists(st.floats(0.0, 0.49), min_size=c + 5, max_size=c + 5))
    base = np.array(low)
    late, early = base.copy(), base.copy()
    late[t0:] = 0.9
    early[t0 - k :] = 0.9
    tta_late = S.time_to_accident(S.RiskTrace("x", late, hz, c), THR)
    tta_early = S.time_to_accident(S.RiskTrace("x", early, hz, c), THR)
    assert tta_late == pytest.approx((c - t0) / hz, abs=1e-12)
    assert tta_early - tta_late == pytest.approx(k / hz, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=0, max_size=8), st.integers(0, 3))
def test_alarm_onsets_count_constructed_bumps(gaps, start_high):
    risk = [0.9] * start_high
    n_bumps = int(start_high > 0)
    for g in gaps:  # a gap below the threshold, then a bump above it
        risk += [0.1] * g + [0.7] * 2
        n_bumps += 1
    risk = np.array(risk + [0.0])
    assert S.alarm_onsets(risk, THR).size == n_bumps


def test_risk_after_impact_changes_no_pre_impact_metric():
    traces = _traces()
    changed = [
        S.RiskTrace(t.episode_id, np.r_[t.risk[: t.collision_tick], np.zeros(3)], t.hz,
                    t.collision_tick, t.scenario, t.source)
        if t.collision_tick is not None else t
        for t in traces
    ]  # fmt: skip
    a = S.streaming_metrics(traces, THR, 2.0)
    b = S.streaming_metrics(changed, THR, 2.0)
    for key in ("mtta_s", "window_auc", "window_ap", "episode_auc", "false_alarms_per_min"):
        assert a[key] == b[key], key


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_tick_expansion_keeps_tta_false_alarms_and_peaks(seed):
    rng = np.random.default_rng(seed)
    rates = Rates(control_hz=20.0, frame_hz=4.0)
    traces = []
    for i in range(4):
        n = int(rng.integers(10, 40))
        c = int(rng.integers(1, n)) if i % 2 == 0 else None
        traces.append(S.RiskTrace(f"e{i}", rng.random(n), rates.frame_hz, c))
    ticks = [S.to_ticks(t, rates) for t in traces]
    assert ticks[0].hz == 20.0 and ticks[0].risk.size == 5 * traces[0].risk.size
    thr = float(rng.random())
    a = S.streaming_metrics(traces, thr, 2.0)
    b = S.streaming_metrics(ticks, thr, 2.0)
    for key in ("mtta_s", "false_alarm_onsets", "false_alarms_per_min", "peak_within_tol"):
        assert a[key] == pytest.approx(b[key], nan_ok=True), key


def test_to_ticks_refuses_a_trace_at_another_rate():
    with pytest.raises(ValueError, match="frame rate"):
        S.to_ticks(S.RiskTrace("x", np.zeros(4), 20.0, None), Rates())


def test_threshold_selection_and_report_groups():
    traces = _traces()
    assert S.select_threshold(traces, 2.0, "recall", recall=0.5) == pytest.approx(0.9)
    thr = S.select_threshold(traces, 2.0)  # Youden over the windows
    assert 0.0 < thr < 1.0
    report = S.streaming_report(traces, thr, 2.0)
    assert set(report["per_scenario"]) == {"highway", "merge"}
    assert set(report["per_source"]) == {"degraded", "expert"}
    # the confound, made visible: each source holds one class only, so its AUC is undefined
    assert np.isnan(report["per_source"]["expert"]["episode_auc"])
    assert report["per_scenario"]["highway"]["n_collision_events"] == 1
    with pytest.raises(ValueError, match="rule"):
        S.select_threshold(traces, 2.0, "best")


def test_report_breaks_down_per_camera_only_when_the_traces_hold_several():
    traces = _traces()
    thr = S.select_threshold(traces, 2.0)
    assert "per_camera" not in S.streaming_report(traces, thr, 2.0)
    filmed = [
        dataclasses.replace(t, meta={"camera": "sim" if i % 2 else "stock 150x600"})
        for i, t in enumerate(traces)
    ]
    report = S.streaming_report(filmed, thr, 2.0)
    assert set(report["per_camera"]) == {"sim", "stock 150x600"}
    for camera, m in report["per_camera"].items():
        alone = [t for t in filmed if t.meta["camera"] == camera]
        assert m == pytest.approx(S.streaming_metrics(alone, thr, 2.0), nan_ok=True)
        assert (m["n_collision_events"], m["n_collision_free"]) == (1, 1)
    assert report["per_camera"]["sim"] != pytest.approx(report["per_camera"]["stock 150x600"])


def test_trace_validation():
    with pytest.raises(ValueError, match="non-empty finite"):
        S.RiskTrace("x", np.array([0.1, np.nan]), 4.0)
    with pytest.raises(ValueError, match="collision_tick"):
        S.RiskTrace("x", np.zeros(3), 4.0, -1)
    with pytest.raises(ValueError, match="hz"):
        S.RiskTrace("x", np.zeros(3), 0.0)
