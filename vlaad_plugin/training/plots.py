"""Plots of a run (matplotlib, Agg, PNG): risk traces MIL vs no-MIL (the paper's Figures 4-5) and
ROC curves.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.heads import ROW_NAMES

__all__ = ["plot_risk_traces", "plot_roc", "write_all"]


def _plt():
    import matplotlib  # optional extra (plots), imported when a plot is drawn

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))


def plot_risk_traces(
    path: str | os.PathLike,
    traces: dict[str, np.ndarray],
    fps: float,
    window: int,
    stride: int,
    thresholds: dict[str, float] | None = None,
    collision_frame: int | None = None,
    title: str = "",
) -> Path:
    """Per-snippet collision probability over time, one line per model.

    Args:
        path: output PNG.
        traces: label -> ``(T,)`` snippet probabilities (e.g. ``{"MIL": ..., "No MIL": ...}``).
        fps: clip frame rate; a snippet is placed at the time of its last frame.
        window: frames per snippet.
        stride: frames between snippet starts.
        thresholds: label -> decision threshold (dashed line).
        collision_frame: marked with a vertical red line.
        title: figure title.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for i, (label, trace) in enumerate(traces.items()):
        trace = np.asarray(trace, dtype=float)
        t = M.snippet_end_frames(trace.size, window, stride) / fps
        (line,) = ax.plot(t, trace, marker="o", ms=3, label=label, color=f"C{i}")
        if thresholds and label in thresholds:
            ax.axhline(thresholds[label], ls="--", lw=0.8, color=line.get_color(), alpha=0.6)
    if collision_frame is not None:
        ax.axvline(collision_frame / fps, color="red", lw=1.5, label="collision")
    ax.set_xlabel("time (s, end of snippet)")
    ax.set_ylabel("collision probability")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    path = Path(path)
    _save(fig, path)
    plt.close(fig)
    return path


def plot_roc(path: str | os.PathLike, curves: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """ROC curves: label -> ``(labels, scores)``; the AUC goes in the legend."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    for label, (y, s) in curves.items():
        fpr, tpr, _ = M.roc_curve(y, s)
        ax.plot(fpr, tpr, label=f"{label} (AUC {M.roc_auc(y, s):.3f})")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1)
    ax.set_xlabel("false-positive rate")
    ax.set_ylabel("true-positive rate")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    path = Path(path)
    _save(fig, path)
    plt.close(fig)
    return path


def write_all(
    out_dir: str | os.PathLike,
    variants: dict[str, Any],
    data,
    idx: np.ndarray,
    window: int,
    stride: int,
    n_collision: int = 2,
    n_normal: int = 3,
) -> list[Path]:
    """The run's plots from `outputs.evaluate_heads` output (first seed of each variant)."""
    out_dir = Path(out_dir)
    written: list[Path] = []
    y = data.labels[idx].numpy().astype(int)
    if 0 < y.sum() < y.size:
        curves = {ROW_NAMES[name].strip("*"): (y, v["_probs"][0]) for name, v in variants.items()}
        written.append(plot_roc(out_dir / "roc.png", curves))
    pair = {k: variants[k] for k in ("full", "no_mil") if k in variants}
    if not pair:
        return written
    labels = {"full": "MIL", "no_mil": "No MIL"}
    thresholds = {labels[k]: v["per_seed"][0]["threshold"] for k, v in pair.items()}
    collisions = [j for j, i in enumerate(idx) if data.records[i].label == "collision"]
    with_frame = [j for j in collisions if data.records[idx[j]].collision_frame is not None]
    normals = [j for j, i in enumerate(idx) if data.records[i].label == "normal"]
    picks = [(j, "collision") for j in (with_frame or collisions)[:n_collision]]
    picks += [(j, "normal") for j in normals[:n_normal]]
    for j, kind in picks:
        rec = data.records[idx[j]]
        traces = {labels[k]: v["_traces"][0][j] for k, v in pair.items()}
        written.append(
            plot_risk_traces(
                out_dir / f"risk_{kind}_{rec.clip_id}.png",
                traces,
                rec.fps or DEFAULT_RATES.frame_hz,
                window,
                stride,
                thresholds,
                rec.collision_frame,
                title=f"{kind} clip {rec.clip_id}: {rec.caption[:80]}",
            )
        )
    return written
