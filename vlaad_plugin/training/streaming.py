"""Streaming metrics: how early the token warns and how often it cries wolf (numpy only).

The inputs are per-tick risk traces of whole episodes, produced the way a policy sees the token
(causally, one value per tick; see `vlaad_plugin.training.episodes` for traces from a scorer and
a clip manifest, or record `RiskToken.step` in a closed loop). Definitions, one per metric:

- **Pre-impact ticks** of a collision episode are the ticks ``t < c`` (``c``: the tick the
  collision is first logged); a closed-loop episode ends at contact, so nothing later is scored.
  Ticks of a collision-free episode are all scored.
- **Windows** (AUC, AP): every scored tick is one window, positive iff a collision follows within
  the horizon H after it (``0 < c - t <= H * hz``; `vlaad_plugin.training.anticipation`).
- **TTA** (as in the DAD / CCD accident-anticipation benchmarks): ``(c - t0) / hz`` with ``t0`` the
  first pre-impact tick whose risk is ``>= threshold``; 0 when the risk never gets there before
  impact. **mTTA** is its mean over collision episodes (misses count 0); ``mtta_warned_s`` averages
  only the warned episodes (the benchmarks' convention for true positives).
- **TTA at 80 % recall**: mTTA at the highest threshold that warns at least 80 % of the collision
  episodes before impact.
- **Peak within ±tol**: the trace's first maximum (the whole trace, aftermath included) lies
  within ``tol`` seconds of the collision.
- **False alarms per minute**: alarm onsets (the risk crossing the threshold upward; a trace that
  starts at or above it counts one) per minute of collision-free episodes.
- **Episode AUC / AP**: one score per episode, its maximum over the scored ticks (the figure a
  user gets by scoring each clip by its highest risk before impact).

Every result carries its counts (collision events, windows, minutes) so no AUC stands alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from vlaad_plugin.rates import Rates
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.anticipation import window_labels

__all__ = [
    "RiskTrace",
    "average_precision",
    "alarm_onsets",
    "time_to_accident",
    "to_ticks",
    "scored_windows",
    "threshold_for_recall",
    "select_threshold",
    "streaming_metrics",
    "streaming_report",
    "THRESHOLD_RULES",
]

THRESHOLD_RULES = ("youden", "recall")
"""How `select_threshold` picks a threshold on validation traces."""


@dataclass(frozen=True)
class RiskTrace:
    """One episode's causal risk, one value per tick.

    Attributes:
        episode_id: a name for the episode (reports and plots).
        risk: ``(T,)`` risk per tick (a probability, or any score with thresholds on its scale).
        hz: ticks per second of ``risk``.
        collision_tick: tick of the collision (index into ``risk``), None for a collision-free
            episode. It may lie past the trace's end (the impact happens after the recorded
            stretch): such a trace has labelled windows but neither a TTA nor false alarms.
        scenario: scenario type (the unit of the per-scenario breakdown).
        source: who drove (the agent), for the per-source breakdown.
    """

    episode_id: str
    risk: np.ndarray
    hz: float
    collision_tick: int | None = None
    scenario: str = ""
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        risk = np.asarray(self.risk, dtype=np.float64).reshape(-1)
        if risk.size == 0 or not np.isfinite(risk).all():
            raise ValueError(
                f"RiskTrace {self.episode_id!r}: expected a non-empty finite risk trace, "
                f"got {risk.size} values"
            )
        object.__setattr__(self, "risk", risk)
        if not (isinstance(self.hz, int | float) and math.isfinite(self.hz) and self.hz > 0):
            raise ValueError(f"RiskTrace {self.episode_id!r}: hz must be > 0, got {self.hz!r}")
        c = self.collision_tick
        if c is not None and (isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 0):
            raise ValueError(
                f"RiskTrace {self.episode_id!r}: collision_tick must be an int >= 0 or None, "
                f"got {c!r}"
            )

    @property
    def collision_free(self) -> bool:
        return self.collision_tick is None

    @property
    def impact_seen(self) -> bool:
        """A collision inside the trace (TTA and peak are defined)."""
        return self.collision_tick is not None and 0 < self.collision_tick < self.risk.size + 1

    @property
    def scored(self) -> np.ndarray:
        """The scored ticks' risk: pre-impact ticks, or the whole collision-free trace."""
        if self.collision_tick is None:
            return self.risk
        return self.risk[: self.collision_tick]

    @property
    def minutes(self) -> float:
        return self.risk.size / self.hz / 60.0


def to_ticks(trace: RiskTrace, rates: Rates) -> RiskTrace:
    """A frame-rate trace (one value per frame) as the per-tick trace RiskToken returns.

    The token takes frame ``i`` at tick ``i * frame_stride`` and holds its value until the next
    frame; the collision first visible on frame ``c`` is placed at tick ``c * frame_stride``.
    """
    if abs(trace.hz - rates.frame_hz) > 1e-9:
        raise ValueError(
            f"to_ticks: the trace runs at {trace.hz:g} Hz, expected the frame rate "
            f"{rates.frame_hz:g} Hz"
        )
    s = rates.frame_stride
    c = None if trace.collision_tick is None else int(trace.collision_tick) * s
    return RiskTrace(
        trace.episode_id,
        np.repeat(trace.risk, s),
        rates.control_hz,
        c,
        trace.scenario,
        trace.source,
        dict(trace.meta),
    )


# ------------------------------------------------------------------------------ primitives


def average_precision(labels, scores) -> float:
    """Average precision, ``sum_n (R_n - R_{n-1}) P_n`` over thresholds (ties enter together).

    The step-wise (not interpolated) area under the precision-recall curve, as scikit-learn's
    ``average_precision_score``; NaN when there is no positive.
    """
    y = np.asarray(labels).astype(np.int64).reshape(-1)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if y.shape != s.shape:
        raise ValueError(f"labels and scores: expected the same length, got {y.size} and {s.size}")
    n_pos = int(y.sum())
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]  # last index of each run of ties
    tps = np.cumsum(y)[last]
    precision = tps / (last + 1)
    recall = tps / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def _auc(labels, scores) -> float:
    y = np.asarray(labels)
    if y.size == 0 or y.min() == y.max():
        return float("nan")
    return M.roc_auc(y, scores)


def alarm_onsets(risk: np.ndarray, threshold: float) -> np.ndarray:
    """Ticks where the risk crosses ``threshold`` upward (tick 0 counts when it starts above)."""
    above = np.asarray(risk) >= threshold
    before = np.r_[False, above[:-1]]
    return np.flatnonzero(above & ~before)


def time_to_accident(trace: RiskTrace, threshold: float) -> float:
    """Seconds from the first pre-impact tick at or above ``threshold`` to the collision (0: none).

    NaN for a trace without a collision inside it.
    """
    if not trace.impact_seen:
        return float("nan")
    hit = np.flatnonzero(trace.scored >= threshold)
    return float(trace.collision_tick - hit[0]) / trace.hz if hit.size else 0.0


def scored_windows(traces: Iterable[RiskTrace], horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Every scored tick of ``traces`` as (labels, scores): positive iff a collision follows
    within ``horizon_s`` (see the module docstring)."""
    labels, scores = [], []
    for tr in traces:
        ticks = np.arange(tr.risk.size)
        lab, valid = window_labels(ticks, tr.collision_tick, tr.hz, horizon_s)
        labels.append(lab[valid])
        scores.append(tr.risk[valid])
    if not labels:
        return np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(labels).astype(np.int64), np.concatenate(scores)


def _pre_impact_max(traces: Sequence[RiskTrace]) -> np.ndarray:
    return np.array([tr.scored.max() if tr.scored.size else -np.inf for tr in traces])


def threshold_for_recall(traces: Sequence[RiskTrace], recall: float = 0.8) -> float:
    """The highest threshold that warns at least ``recall`` of the collision episodes before
    impact (NaN without collision episodes)."""
    peaks = np.sort(_pre_impact_max([t for t in traces if t.impact_seen]))[::-1]
    if peaks.size == 0:
        return float("nan")
    need = max(1, math.ceil(recall * peaks.size - 1e-9))
    return float(peaks[need - 1])


def select_threshold(
    traces: Sequence[RiskTrace], horizon_s: float, rule: str = "youden", recall: float = 0.8
) -> float:
    """A threshold chosen on (validation) traces.

    Args:
        rule: ``"youden"``: Youden's J over the scored windows (positive: a collision within the
            horizon); ``"recall"``: `threshold_for_recall` at ``recall``.
    """
    if rule not in THRESHOLD_RULES:
        raise ValueError(f"rule: expected one of {THRESHOLD_RULES}, got {rule!r}")
    if rule == "recall":
        return threshold_for_recall(traces, recall)
    labels, scores = scored_windows(traces, horizon_s)
    if labels.size == 0 or labels.min() == labels.max():
        return float("nan")
    return float(M.youden_threshold(labels, scores)[0])


# ------------------------------------------------------------------------------ the report


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _tta_summary(collisions: Sequence[RiskTrace], threshold: float) -> dict[str, float]:
    tta = [time_to_accident(t, threshold) for t in collisions]
    warned = [x for x in tta if x > 0]
    return {
        "mtta_s": _mean(tta),
        "mtta_warned_s": _mean(warned),
        "warned_share": len(warned) / len(tta) if tta else float("nan"),
    }


def streaming_metrics(
    traces: Sequence[RiskTrace],
    threshold: float,
    horizon_s: float,
    *,
    tolerance_s: float = 1.0,
    recall: float = 0.8,
) -> dict[str, float | int]:
    """Every streaming metric of one set of traces at one (validation-chosen) threshold."""
    traces = list(traces)
    collisions = [t for t in traces if t.impact_seen]
    free = [t for t in traces if t.collision_free]
    labels, scores = scored_windows(traces, horizon_s)
    episodes = collisions + free
    ep_labels = np.r_[np.ones(len(collisions)), np.zeros(len(free))].astype(np.int64)
    ep_scores = _pre_impact_max(episodes)
    peaks = [
        abs(int(np.argmax(t.risk)) - int(t.collision_tick)) / t.hz <= tolerance_s + 1e-9
        for t in collisions
    ]
    onsets = sum(alarm_onsets(t.risk, threshold).size for t in free)
    minutes = sum(t.minutes for t in free)
    r_thr = threshold_for_recall(collisions, recall)
    out: dict[str, float | int] = {
        "threshold": float(threshold),
        "horizon_s": float(horizon_s),
        "n_episodes": len(traces),
        "n_collision_events": len(collisions),
        "n_collision_free": len(free),
        "n_windows": int(labels.size),
        "n_positive_windows": int(labels.sum()),
        "window_auc": _auc(labels, scores),
        "window_ap": average_precision(labels, scores) if labels.size else float("nan"),
        "episode_auc": _auc(ep_labels, ep_scores),
        "episode_ap": average_precision(ep_labels, ep_scores) if episodes else float("nan"),
        **_tta_summary(collisions, threshold),
        "recall_target": float(recall),
        "recall_threshold": r_thr,
        "tta_at_recall_s": _tta_summary(collisions, r_thr)["mtta_s"] if collisions else math.nan,
        "peak_within_tol": _mean(peaks),
        "tolerance_s": float(tolerance_s),
        "false_alarm_onsets": int(onsets),
        "collision_free_minutes": float(minutes),
        "false_alarms_per_min": onsets / minutes if minutes > 0 else float("nan"),
    }
    return out


def _grouped(
    traces: Sequence[RiskTrace], key: Callable[[RiskTrace], str], **kwargs
) -> dict[str, dict]:
    groups: dict[str, list[RiskTrace]] = {}
    for t in traces:
        groups.setdefault(key(t), []).append(t)
    return {k: streaming_metrics(v, **kwargs) for k, v in sorted(groups.items())}


def streaming_report(
    traces: Sequence[RiskTrace],
    threshold: float,
    horizon_s: float,
    *,
    tolerance_s: float = 1.0,
    recall: float = 0.8,
) -> dict[str, dict]:
    """`streaming_metrics` overall, per scenario and per source (agent); also per camera
    (``meta["camera"]``) when the traces come from more than one."""
    kwargs = dict(threshold=threshold, horizon_s=horizon_s, tolerance_s=tolerance_s, recall=recall)
    report = {
        "overall": streaming_metrics(traces, **kwargs),
        "per_scenario": _grouped(traces, lambda t: t.scenario or "?", **kwargs),
        "per_source": _grouped(traces, lambda t: t.source or "?", **kwargs),
    }
    if len({t.meta.get("camera") for t in traces}) > 1:
        report["per_camera"] = _grouped(traces, lambda t: t.meta.get("camera") or "?", **kwargs)
    return report
