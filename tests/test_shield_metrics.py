"""Shield thresholds (Youden J, or an intervention budget, on training episodes), intervention and
false-intervention rates."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.closedloop.shield_metrics import (
    budget_threshold,
    calibrate_thresholds,
    collision_steps,
    collision_within,
    first_contact_s,
    intervention_summary,
    replay_rates,
    replay_shield,
    tick_matched_auc,
    warning_summary,
    youden_threshold,
)
from vlaad_plugin.shield import ShieldConfig


def _record(route, seed, ticks, crash_tick=None, risk=None, log=None, oracle=None):
    rec = {"route": route, "seed": seed, "ticks": ticks, "infractions": []}
    if crash_tick is not None:
        rec["infractions"] = [{"type": "vehicle", "tick": crash_tick}, {"type": "stuck", "tick": 3}]
    if risk is not None:
        rec["risk"] = risk
    stats = {}
    if log is not None:
        stats["shield_episode"] = log
    if oracle is not None:
        stats["traces"] = {"oracle": oracle}
    rec["token_stats"] = stats
    return rec


def test_labels_mark_the_horizon_before_each_collision():
    rec = _record("r", 0, 10, crash_tick=8)
    assert collision_steps(rec) == [7]  # stuck is not a contact; tick 8 = step 7
    assert collision_within(10, [7], 3).tolist() == [False] * 5 + [True] * 3 + [False] * 2
    assert collision_within(4, [1], 5).tolist() == [True, True, False, False]
    assert not collision_within(5, [], 3).any()


def test_youden_by_hand_and_degenerate_cases():
    scores = [0.1, 0.2, 0.3, 0.8, 0.9, 0.4]
    labels = [False, False, False, True, True, False]
    r = youden_threshold(scores, labels)
    assert r["threshold"] == pytest.approx(0.8) and r["j"] == 1.0  # ties -> the highest
    assert r["positives"] == 2 and r["negatives"] == 4
    assert youden_threshold([0.1, 0.2], [False, False])["threshold"] is None
    assert youden_threshold([0.0, 0.0, 0.5], [True, False, False])["threshold"] is None  # J <= 0
    assert youden_threshold([0.0, 0.0, 0.5], [False, False, True])["threshold"] == 0.5


@settings(max_examples=50, deadline=None)
@given(
    data=st.lists(st.tuples(st.floats(0, 1), st.booleans()), min_size=2, max_size=80),
)
def test_youden_is_the_best_threshold_over_the_scores(data):
    s = np.array([d[0] for d in data])
    y = np.array([d[1] for d in data])
    r = youden_threshold(s, y)
    if y.all() or not y.any() or r["threshold"] is None:
        assert r["threshold"] is None
        assert y.all() or not y.any() or r["j"] <= 0.0
        return

    def j(t):
        return (s[y] >= t).mean() - (s[~y] >= t).mean()

    assert r["j"] == pytest.approx(j(r["threshold"]))
    assert all(j(max(t, 1e-3)) <= r["j"] + 1e-12 for t in s)


def test_calibrate_over_episodes():
    records = [
        _record(
            "a", 0, 6, crash_tick=6, risk=[0, 0, 0.1, 0.2, 0.7, 0.9], oracle=[0, 0, 0, 0, 0.5, 1]
        ),
        _record("b", 0, 6, risk=[0.1, 0.2, 0.1, 0.3, 0.2, 0.1], oracle=[0] * 6),
    ]
    out = calibrate_thresholds(records, ["risk", "oracle"], horizon_ticks=2)
    assert out["risk"]["threshold"] == pytest.approx(0.7) and out["risk"]["j"] == 1.0
    assert out["oracle"]["threshold"] == pytest.approx(0.5) and out["oracle"]["episodes"] == 2
    with pytest.raises(ValueError, match="no episode record"):
        calibrate_thresholds(records, ["vlaad"], 2)


def test_warning_by_hand_and_beside_the_calibration():
    records = [
        _record("a", 0, 4, crash_tick=4, risk=[0.1, 0.2, 0.6, 0.9]),  # ticks 2, 3 positive
        _record("b", 0, 3, risk=[0.3, 0.6, 0.0]),
    ]
    w = warning_summary(records, "risk", horizon_ticks=2)
    # positives 0.6, 0.9 against negatives 0.1, 0.2, 0.3, 0.6, 0.0: 9.5 of 10 pairs won
    assert w["auc"] == pytest.approx(0.95) and w["ap"] == pytest.approx((1 + 2 / 3) / 2)
    assert (w["ticks"], w["positives"], w["episodes"]) == (7, 2, 2)
    assert calibrate_thresholds(records, ["risk"], 2)["risk"]["warning"] == w
    calm = warning_summary([records[1]], "risk", 2)  # no positive tick: no AUC, no AP
    assert calm["auc"] is None and calm["ap"] is None and calm["positives"] == 0
    with pytest.raises(ValueError, match="no episode record"):
        warning_summary(records, "oracle", 2)


@settings(max_examples=40, deadline=None)
@given(
    episodes=st.lists(
        st.tuples(
            st.lists(st.floats(0, 1), min_size=1, max_size=12), st.one_of(st.none(), st.integers())
        ),
        min_size=1,
        max_size=5,
    ),
    horizon=st.integers(1, 4),
)
def test_warning_auc_is_the_share_of_positive_negative_pairs_won(episodes, horizon):
    records, scores, labels = [], [], []
    for i, (risk, crash) in enumerate(episodes):
        tick = None if crash is None else 1 + crash % len(risk)
        records.append(_record(f"r{i}", 0, len(risk), crash_tick=tick, risk=risk))
        scores += risk
        labels += collision_within(len(risk), collision_steps(records[-1]), horizon).tolist()
    w = warning_summary(records, "risk", horizon)
    pos = [s for s, y in zip(scores, labels, strict=True) if y]
    neg = [s for s, y in zip(scores, labels, strict=True) if not y]
    assert (w["ticks"], w["positives"]) == (len(scores), len(pos))
    if not pos or not neg:
        assert w["auc"] is None
        return
    won = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)
    assert w["auc"] == pytest.approx(won / (len(pos) * len(neg)))


def test_intervention_summary_against_the_baseline_twin():
    log_a = {"ticks": 10, "interventions": 4, "engagements": 2, "intervals": [[1, 3], [6, 8]]}
    log_b = {"ticks": 10, "interventions": 1, "engagements": 1, "intervals": [[2, 3]]}
    log_c = {"ticks": 10, "interventions": 0, "engagements": 0, "intervals": []}
    shielded = [
        _record("a", 0, 10, log=log_a),
        _record("b", 0, 10, log=log_b),
        _record("c", 0, 10, log=log_c),
    ]
    # Unshielded, route a crashed at tick 9 (step 8): with horizon 3, steps 6-8 are "right".
    baseline = [_record("a", 0, 9, crash_tick=9), _record("b", 0, 10), _record("c", 0, 10)]
    s = intervention_summary(shielded, baseline, horizon_ticks=3)
    assert s["interventions"] == 5 and s["ticks"] == 30
    assert s["intervention_rate"] == pytest.approx(5 / 30)
    assert s["false_interventions"] == 3  # ticks 1, 2 of a and 2 of b
    assert s["false_intervention_rate"] == pytest.approx(3 / 5)
    assert s["episodes_with_interventions"] == 2 and s["false_episode_rate"] == 0.5
    own = intervention_summary(shielded, None, horizon_ticks=3)
    assert own["false_interventions"] == 5 and own["judged_on"] == "shielded episodes"
    with pytest.raises(ValueError, match="no shield log"):
        intervention_summary(baseline, None, 3)


# -- the budget rule: the lowest threshold whose replayed shield fits an intervention budget ---

# Hold 2: at 0.1 (release < 0.05) ticks 0-7 are overridden, at 0.5 (release < 0.4) ticks 5-7,
# at 0.9 ticks 7-8 (the hold outlasts the risk): 8, 3 and 2 of 10 ticks.
STEPS = [0.1] * 5 + [0.5] * 2 + [0.9] + [0.0] * 2


def test_replay_rates_count_the_held_ticks():
    rates = replay_rates([STEPS], [0.1, 0.5, 0.9], min_hold_ticks=2)
    assert rates.tolist() == pytest.approx([0.8, 0.3, 0.2])
    assert replay_shield(STEPS, ShieldConfig(0.9, min_hold_ticks=2)).nonzero()[0].tolist() == [7, 8]
    assert replay_rates([], [0.5]).tolist() == [0.0]


@pytest.mark.parametrize(
    ("budget", "threshold"), [(0.8, 1e-3), (0.5, 0.5), (0.3, 0.5), (0.25, 0.9), (0.1, None)]
)
def test_budget_threshold_by_hand(budget, threshold):
    r = budget_threshold([STEPS], budget, min_hold_ticks=2)
    assert r["threshold"] == (None if threshold is None else pytest.approx(threshold))
    assert r["budget"] == budget and r["candidates"] == 4  # 1e-3 (the floor), 0.1, 0.5, 0.9
    if threshold is not None:
        assert r["rate"] <= budget
    with pytest.raises(ValueError, match="budget"):
        budget_threshold([STEPS], 1.5)


_traces = st.lists(
    st.lists(st.sampled_from([0.0, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9, 1.0]), max_size=40),
    min_size=1,
    max_size=4,
)


@settings(max_examples=60, deadline=None)
@given(traces=_traces, budget=st.floats(0.0, 1.0), hold=st.integers(1, 6))
def test_the_budget_threshold_is_the_lowest_that_fits(traces, budget, hold):
    r = budget_threshold(traces, budget, min_hold_ticks=hold)
    flat = [x for t in traces for x in t]
    cands = sorted({max(x, 1e-3) for x in flat})
    ticks = len(flat)

    def rate(thr):  # RiskShield itself, episode by episode
        cfg = ShieldConfig(thr, min_hold_ticks=hold)
        return sum(int(replay_shield(t, cfg).sum()) for t in traces) / ticks if ticks else 0.0

    assert replay_rates(traces, cands, min_hold_ticks=hold) == pytest.approx(
        [rate(c) for c in cands]
    )
    if r["threshold"] is None:
        assert all(rate(c) > budget for c in cands)
        return
    assert rate(r["threshold"]) <= budget  # never over the budget
    assert r["rate"] == pytest.approx(rate(r["threshold"]))
    assert all(rate(c) > budget for c in cands if c < r["threshold"])  # the most recall


def test_calibrate_budget_rule_records_the_replay_and_keeps_youden_beside_it():
    records = [
        _record("a", 0, 10, crash_tick=9, risk=STEPS),  # steps 6-8 positive with horizon 3
        _record("b", 0, 10, risk=[0.1] * 10),
    ]
    youden = calibrate_thresholds(records, ["risk"], horizon_ticks=3)["risk"]
    assert youden["rule"] == "youden" and youden["threshold"] == pytest.approx(0.5)
    assert youden["j"] == pytest.approx(2 / 3 - 1 / 17)  # 0.5: 2 of 3 positives, 1 of 17 negatives
    out = calibrate_thresholds(records, ["risk"], 3, rule="budget", budget=0.1, min_hold_ticks=2)[
        "risk"
    ]
    # 0.1 overrides 18 of 20 ticks, 0.5 3 (ticks 5-7 of a), 0.9 2 (7-8): 0.9 fits 0.1
    assert out["rule"] == "budget" and out["threshold"] == pytest.approx(0.9)
    assert out["rate"] == pytest.approx(0.1) and out["youden"]["threshold"] == youden["threshold"]
    rep = out["replay"]
    assert rep["intervention_rate"] == pytest.approx(0.1)
    assert rep["tick_recall"] == pytest.approx(2 / 3) and rep["false_share"] == 0.0
    assert rep["events"] == 1 and rep["event_recall"] == 1.0
    with pytest.raises(ValueError, match="rule"):
        calibrate_thresholds(records, ["risk"], 3, rule="roc")


def test_tick_matched_auc_by_hand_and_the_clock_alone():
    # tick 0: a+ 0.5 vs b- 0.4 (won); tick 1: a+ 0.1 vs b- 0.2 (lost); tick 2: only b
    records = [
        _record("a", 0, 2, crash_tick=2, risk=[0.5, 0.1]),
        _record("b", 0, 3, risk=[0.4, 0.2, 0.9]),
    ]
    w = warning_summary(records, "risk", horizon_ticks=3)
    assert w["auc_tick_matched"] == pytest.approx(0.5)
    # plain: positives 0.5, 0.1 against 0.4, 0.2, 0.9: 2 of 6 pairs won
    assert w["auc"] == pytest.approx(2 / 6)
    # the clock (-tick): positives at ticks 0, 1 vs negatives at 0, 1, 2: 0.5 + 1 + 1 + 0 + 0.5 + 1
    assert w["auc_clock"] == pytest.approx(4 / 6)
    assert tick_matched_auc([np.array([0.3])], [np.array([True])]) is None  # no pair at any tick


@settings(max_examples=40, deadline=None)
@given(
    episodes=st.lists(
        st.tuples(
            st.lists(st.sampled_from([0.0, 0.25, 0.5, 1.0]), min_size=1, max_size=10),
            st.one_of(st.none(), st.integers()),
        ),
        min_size=1,
        max_size=6,
    ),
    horizon=st.integers(1, 4),
)
def test_tick_matched_auc_is_the_share_of_same_tick_pairs_won(episodes, horizon):
    scores, labels = [], []
    for risk, crash in episodes:
        steps = [] if crash is None else [crash % len(risk)]
        scores.append(np.array(risk))
        labels.append(collision_within(len(risk), steps, horizon))
    won = pairs = 0.0
    for i, (s_i, y_i) in enumerate(zip(scores, labels, strict=True)):
        for j, (s_j, y_j) in enumerate(zip(scores, labels, strict=True)):
            for t in range(min(len(y_i), len(y_j))):
                if i != j and y_i[t] and not y_j[t]:
                    won += (s_i[t] > s_j[t]) + 0.5 * (s_i[t] == s_j[t])
                    pairs += 1
    got = tick_matched_auc(scores, labels)
    assert got is None if not pairs else got == pytest.approx(won / pairs)
    # any trace that is a function of the tick alone carries no information once matched
    clock = [np.cos(np.arange(len(y), dtype=float)) for y in labels]
    assert tick_matched_auc(clock, labels) in (None, pytest.approx(0.5))


def test_warning_from_a_tick_on_keeps_the_whole_episodes_labels():
    records = [
        _record("a", 0, 4, crash_tick=4, risk=[0.9, 0.2, 0.6, 0.9]),  # ticks 2, 3 positive
        _record("b", 0, 3, risk=[0.3, 0.6, 0.0]),
    ]
    w = warning_summary(records, "risk", 2, from_tick=2)  # a: 0.6 +, 0.9 +; b: 0.0 -
    assert (w["auc"], w["ticks"], w["positives"], w["episodes"]) == (1.0, 3, 2, 2)
    gone = warning_summary(records, "risk", 2, from_tick=9)
    assert (gone["auc"], gone["ticks"], gone["episodes"]) == (None, 0, 0)
    assert warning_summary([], "risk", 2)["ticks"] == 0  # no episode: nothing scored
    with pytest.raises(ValueError, match="from_tick"):
        warning_summary(records, "risk", 2, from_tick=-1)
    with pytest.raises(TypeError, match="from_tick"):
        warning_summary(records, "risk", 2, from_tick=1.5)


def test_first_contact_times_count_from_a_tick():
    records = [
        _record("a", 0, 10, crash_tick=8),  # step 7; the stuck at tick 3 is not a contact
        _record("b", 0, 10),
        _record("c", 0, 10, crash_tick=2),  # step 1
    ]
    assert first_contact_s(records, 10.0) == [pytest.approx(0.8), pytest.approx(0.2)]
    assert first_contact_s(records, 10.0, after_tick=4) == [pytest.approx(0.4), pytest.approx(-0.2)]
