"""Open-loop metrics: AUC, Youden's J threshold, F1 / accuracy at a threshold, seed statistics,
and temporal localisation of snippet risk traces (numpy only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "roc_curve",
    "roc_auc",
    "youden_threshold",
    "binary_metrics",
    "mean_std",
    "snippet_end_frames",
    "LocalisationResult",
    "localisation_metrics",
    "sigmoid",
]


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    pos = x >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-x[pos]))
    e = np.exp(x[~pos])
    out[~pos] = e / (1.0 + e)
    return out


def _check_scores(labels, scores) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(labels)
    s = np.asarray(scores, dtype=np.float64)
    if y.ndim != 1 or s.shape != y.shape:
        raise ValueError(
            f"expected labels and scores as 1-D arrays of the same length, got shapes "
            f"{y.shape} and {s.shape}"
        )
    if not np.isin(y, (0, 1)).all():
        raise ValueError(f"labels must be 0/1 (1 = collision), got values {np.unique(y)[:5]}")
    if not np.isfinite(s).all():
        raise ValueError("scores contain NaN or inf (diverged training?)")
    return y.astype(np.int64), s


def roc_curve(labels, scores) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC curve for "positive if score >= threshold".

    Returns:
        ``(fpr, tpr, thresholds)``, thresholds strictly decreasing, the first one ``+inf``
        (nothing predicted positive), so the curve starts at (0, 0) and ends at (1, 1).
    """
    y, s = _check_scores(labels, scores)
    n_pos = int(y.sum())
    n_neg = int(y.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        raise ValueError(
            f"ROC needs both classes; got {n_pos} collision and {n_neg} normal samples "
            "(is the evaluation split one class only?)"
        )
    order = np.argsort(-s, kind="mergesort")
    s_sorted = s[order]
    y_sorted = y[order]
    # Last index of each run of equal scores: ties enter the curve together.
    distinct = np.r_[np.nonzero(np.diff(s_sorted))[0], s_sorted.size - 1]
    tps = np.cumsum(y_sorted)[distinct]
    fps = (distinct + 1) - tps
    tpr = np.r_[0.0, tps / n_pos]
    fpr = np.r_[0.0, fps / n_neg]
    thresholds = np.r_[np.inf, s_sorted[distinct]]
    return fpr, tpr, thresholds


def roc_auc(labels, scores) -> float:
    """Area under the ROC curve (trapezoidal; ties count one half)."""
    fpr, tpr, _ = roc_curve(labels, scores)
    return float(np.trapezoid(tpr, fpr))


def youden_threshold(labels, scores) -> tuple[float, float]:
    """The threshold maximising Youden's J = TPR - FPR (positive if score >= threshold).

    Ties in J keep the highest threshold (fewest alarms). The returned value sits halfway between
    the chosen score and the next lower score: it makes the same decisions on these samples as
    the score itself but leaves a margin on both sides for new data.

    Returns:
        ``(threshold, J)``.
    """
    fpr, tpr, thr = roc_curve(labels, scores)
    j = tpr - fpr
    j[0] = -np.inf  # the +inf threshold predicts nothing positive; never the answer
    k = int(np.argmax(j))
    tau = float(thr[k]) if k + 1 >= thr.size else 0.5 * float(thr[k] + thr[k + 1])
    return tau, float(j[k])


def binary_metrics(labels, scores, threshold: float) -> dict[str, float]:
    """F1, accuracy, balanced accuracy, precision, recall, TPR/FPR at ``score >= threshold``."""
    y, s = _check_scores(labels, scores)
    pred = s >= threshold
    tp = int(np.sum(pred & (y == 1)))
    fp = int(np.sum(pred & (y == 0)))
    fn = int(np.sum(~pred & (y == 1)))
    tn = int(np.sum(~pred & (y == 0)))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    tnr = tn / (tn + fp) if tn + fp else 0.0
    return {
        "f1": f1,
        "accuracy": (tp + tn) / y.size,
        "balanced_accuracy": 0.5 * (recall + tnr),
        "precision": precision,
        "recall": recall,
        "fpr": fp / (fp + tn) if fp + tn else 0.0,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
    }


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1; 0.0 for a single value). NaNs are skipped."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size == 1:
        return float(v[0]), 0.0
    return float(v.mean()), float(v.std(ddof=1))


def snippet_end_frames(n_snippets: int, window: int, stride: int) -> np.ndarray:
    """Index of the last frame of each snippet ``t`` (frames ``[t*stride, t*stride + window)``).

    A snippet's score is first available at its last frame (the causal RiskToken time), so that is
    the time assigned to it.
    """
    return np.arange(n_snippets) * stride + window - 1


@dataclass(frozen=True)
class LocalisationResult:
    """Temporal localisation over a set of clips (see :func:`localisation_metrics`)."""

    n_collision_clips: int
    peak_within_tol: float  # share of collision clips whose peak snippet is within +-tol s
    warned_share: float  # share of collision clips with a threshold crossing at or before impact
    lead_time_mean_s: float  # mean lead time over warned clips (NaN if none)
    lead_time_median_s: float
    n_normal_clips: int
    false_alarm_rate: float  # share of normal-clip snippets at or above the threshold
    normal_clip_alarm_share: float  # share of normal clips with at least one alarm

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def localisation_metrics(
    traces: Sequence[np.ndarray],
    labels: Sequence[int],
    collision_frames: Sequence[int | None],
    fps: Sequence[float],
    threshold: float,
    window: int,
    stride: int,
    tolerance_s: float = 1.0,
) -> LocalisationResult:
    """Temporal localisation of per-snippet risk traces.

    Args:
        traces: per clip, ``(T_i,)`` snippet probabilities (or logits, with a matching threshold).
        labels: per clip, 1 = collision.
        collision_frames: per clip, the 0-based collision frame index or None (collision clips
            without one are left out of the peak / lead-time figures).
        fps: per clip, frames per second of the clip.
        threshold: alarm threshold (same scale as the traces).
        window: frames per snippet (the backbone's K).
        stride: frames between snippet starts.
        tolerance_s: the peak counts as localised when within this many seconds of the collision.
    """
    if not (len(traces) == len(labels) == len(collision_frames) == len(fps)):
        raise ValueError(
            f"traces, labels, collision_frames and fps must have one entry per clip; got "
            f"{len(traces)}, {len(labels)}, {len(collision_frames)}, {len(fps)}"
        )
    peaks: list[bool] = []
    leads: list[float] = []
    warned: list[bool] = []
    alarms = 0
    normal_snippets = 0
    normal_alarm_clips: list[bool] = []
    for trace, y, cf, f in zip(traces, labels, collision_frames, fps, strict=True):
        trace = np.asarray(trace, dtype=np.float64).reshape(-1)
        if trace.size == 0:
            continue
        if int(y) == 1:
            if cf is None:
                continue
            ends = snippet_end_frames(trace.size, window, stride)
            peak_frame = ends[int(np.argmax(trace))]
            peaks.append(abs(peak_frame - int(cf)) / float(f) <= tolerance_s + 1e-9)
            before = np.nonzero((trace >= threshold) & (ends <= int(cf)))[0]
            if before.size:
                warned.append(True)
                leads.append((int(cf) - ends[before[0]]) / float(f))
            else:
                warned.append(False)
        else:
            above = trace >= threshold
            alarms += int(above.sum())
            normal_snippets += trace.size
            normal_alarm_clips.append(bool(above.any()))
    nan = float("nan")
    return LocalisationResult(
        n_collision_clips=len(peaks),
        peak_within_tol=float(np.mean(peaks)) if peaks else nan,
        warned_share=float(np.mean(warned)) if warned else nan,
        lead_time_mean_s=float(np.mean(leads)) if leads else nan,
        lead_time_median_s=float(np.median(leads)) if leads else nan,
        n_normal_clips=len(normal_alarm_clips),
        false_alarm_rate=alarms / normal_snippets if normal_snippets else nan,
        normal_clip_alarm_share=float(np.mean(normal_alarm_clips)) if normal_alarm_clips else nan,
    )
