"""Tests for vlaad_plugin.training.metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.training import metrics as M


def _pairwise_auc(y, s):
    pos = s[y == 1]
    neg = s[y == 0]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return wins / (pos.size * neg.size)


def test_auc_simple_cases():
    assert M.roc_auc([0, 0, 1, 1], [0.1, 0.2, 0.8, 0.9]) == 1.0
    assert M.roc_auc([0, 0, 1, 1], [0.9, 0.8, 0.2, 0.1]) == 0.0
    assert M.roc_auc([0, 1], [0.5, 0.5]) == 0.5
    # one inversion out of four pairs
    assert M.roc_auc([0, 0, 1, 1], [0.1, 0.6, 0.5, 0.9]) == pytest.approx(0.75)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1), st.integers(0, 6)), min_size=2, max_size=40))
def test_auc_matches_pairwise_definition(pairs):
    y = np.array([p[0] for p in pairs])
    s = np.array([p[1] for p in pairs], dtype=float)  # small integer range: many ties
    if y.min() == y.max():
        with pytest.raises(ValueError, match="both classes"):
            M.roc_auc(y, s)
        return
    assert M.roc_auc(y, s) == pytest.approx(_pairwise_auc(y, s), abs=1e-12)


def test_youden_on_constructed_roc():
    # scores:   0.1 0.2 0.3 0.4 0.5 0.6 0.7 0.8
    # labels:    0   0   1   0   1   1   0   1
    y = np.array([0, 0, 1, 0, 1, 1, 0, 1])
    s = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    # J(t) = TPR - FPR for "s >= t":
    # t=0.8: 1/4-0 = .25; 0.7: .25-.25 = 0; 0.6: .5-.25=.25; 0.5: .75-.25=.5; 0.4: .75-.5=.25
    # 0.3: 1-.5 = .5; 0.2: 1-.75=.25; 0.1: 0. Max .5 at 0.5 and 0.3 -> keep the higher, 0.5,
    # returned halfway to the next lower score (0.4): 0.45, the same decisions with a margin.
    tau, j = M.youden_threshold(y, s)
    assert tau == pytest.approx(0.45)
    assert j == pytest.approx(0.5)
    m = M.binary_metrics(y, s, tau)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (3, 1, 1, 3)
    assert m["accuracy"] == pytest.approx(0.75)
    assert m["f1"] == pytest.approx(0.75)


def test_youden_threshold_separates_perfectly_separable_scores():
    y = np.array([0, 0, 0, 1, 1])
    s = np.array([0.1, 0.2, 0.3, 0.7, 0.9])
    tau, j = M.youden_threshold(y, s)
    assert j == 1.0 and tau == pytest.approx(0.5)
    assert M.binary_metrics(y, s, tau)["accuracy"] == 1.0


def test_roc_curve_endpoints_and_ties():
    fpr, tpr, thr = M.roc_curve([0, 1, 1, 0], [0.5, 0.5, 0.9, 0.1])
    assert (fpr[0], tpr[0]) == (0.0, 0.0) and (fpr[-1], tpr[-1]) == (1.0, 1.0)
    assert np.isinf(thr[0]) and np.all(np.diff(thr[1:]) < 0)
    assert thr.size == 4  # inf + three distinct scores


def test_metric_input_errors():
    with pytest.raises(ValueError, match="0/1"):
        M.roc_auc([0, 2], [0.1, 0.2])
    with pytest.raises(ValueError, match="NaN"):
        M.roc_auc([0, 1], [0.1, float("nan")])
    with pytest.raises(ValueError, match="same length"):
        M.roc_auc([0, 1], [0.1])


def test_mean_std():
    assert M.mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)
    assert M.mean_std([4.0]) == (4.0, 0.0)
    assert all(math.isnan(x) for x in M.mean_std([]))


def test_sigmoid_stable():
    out = M.sigmoid(np.array([-1000.0, 0.0, 1000.0]))
    assert out.tolist() == [0.0, 0.5, 1.0]


def test_localisation_metrics_constructed():
    # window 8, stride 2, fps 4: snippet t ends at frame 2t + 7.
    window, stride, fps = 8, 2, 4.0
    # collision clip A: collision frame 15; peak at t=4 (end 15) -> within 1 s;
    # first crossing (>= .5) at t=2 (end 11) -> lead (15 - 11)/4 = 1.0 s
    a = np.array([0.1, 0.2, 0.6, 0.7, 0.9, 0.3])
    # collision clip B: collision frame 7; peak at t=5 (end 17) -> 2.5 s off; no crossing before
    b = np.array([0.1, 0.1, 0.1, 0.1, 0.2, 0.8])
    # normal clips: 1 alarm in 8 snippets
    c = np.array([0.1, 0.6, 0.2, 0.1])
    d = np.array([0.1, 0.1, 0.1, 0.1])
    res = M.localisation_metrics(
        [a, b, c, d], [1, 1, 0, 0], [15, 7, None, None], [fps] * 4, 0.5, window, stride
    )
    assert res.n_collision_clips == 2
    assert res.peak_within_tol == 0.5
    assert res.warned_share == 0.5
    assert res.lead_time_mean_s == pytest.approx(1.0)
    assert res.false_alarm_rate == pytest.approx(1 / 8)
    assert res.normal_clip_alarm_share == 0.5
    assert set(res.to_dict()) >= {"peak_within_tol", "false_alarm_rate", "lead_time_mean_s"}
    with pytest.raises(ValueError, match="one entry per clip"):
        M.localisation_metrics([a], [1, 0], [1], [4.0], 0.5, 8, 2)
