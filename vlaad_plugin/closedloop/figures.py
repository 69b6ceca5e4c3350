"""Figures of issue 15: every row's DS and Col/km with bootstrap intervals (one stack, or all
stacks side by side), and one episode where a shield avoided the collision its unshielded twin had
(strips of frames of both episodes over the shield's risk trace and overrides).

They are drawn from results objects' per-episode records (`report.build_results`), so they can be
redrawn from any results.json that keeps the records' ``risk`` traces; the frames, which records
do not keep, come from replaying the two episodes (the rollouts are seeded and deterministic:
`vlaad_plugin.pipeline.diagnosis.replay_shield_episode`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write
from vlaad_plugin.closedloop.metrics import COLLISION_TYPES
from vlaad_plugin.closedloop.shield_metrics import collision_steps, shield_episode
from vlaad_plugin.closedloop.stats import bootstrap_mean_ci, bootstrap_ratio_ci, route_means
from vlaad_plugin.closedloop.tables import ROW_LABELS, SHIELD_ROWS

__all__ = [
    "avoided_collision",
    "frame_ticks",
    "plot_rows_ci",
    "plot_shield_episode",
    "plot_stacks_ci",
    "row_intervals",
]


def row_intervals(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean DS over routes and Col/km, each with its bootstrap 95 % interval over routes."""
    ds = list(route_means(records).values())
    collisions: dict[str, float] = {}
    km: dict[str, float] = {}
    for r in records:
        route = str(r["route"])
        hits = sum(1 for i in r["infractions"] if i.get("type") in COLLISION_TYPES)
        collisions[route] = collisions.get(route, 0.0) + hits
        km[route] = km.get(route, 0.0) + float(r["km"])
    routes = sorted(km)
    total_km = sum(km.values())
    return {
        "ds": float(np.mean(ds)),
        "ds_ci95": bootstrap_mean_ci(ds),
        "col_per_km": sum(collisions.values()) / total_km if total_km > 0 else float("nan"),
        "col_per_km_ci95": bootstrap_ratio_ci(
            [collisions[r] for r in routes], [km[r] for r in routes]
        ),
    }


def _save(fig: Any, path: Path) -> Path:
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, bbox_inches="tight"))


def _pyplot() -> Any:
    import matplotlib  # the [plots] extra, imported on use

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _bars(ax: Any, results: Mapping[str, Any], key: str, label: str) -> None:
    """One bar per row of ``results`` with its bootstrap 95 % interval (``key``: ds | col_per_km)."""
    rows = [r for r in results["rows"] if results["rows"][r]]
    stats = [row_intervals(results["rows"][r]) for r in rows]
    x = np.arange(len(rows))
    mean = np.array([s[key] for s in stats])
    lo = np.array([s[f"{key}_ci95"][0] for s in stats])
    hi = np.array([s[f"{key}_ci95"][1] for s in stats])
    err = np.stack([np.clip(mean - lo, 0, None), np.clip(hi - mean, 0, None)])
    colors = ["tab:orange" if r in SHIELD_ROWS else "tab:blue" for r in rows]
    ax.bar(x, mean, yerr=np.nan_to_num(err), capsize=3, color=colors, alpha=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels([ROW_LABELS.get(r, r) for r in rows], rotation=40, ha="right", fontsize=7)
    ax.set_ylabel(label)


def plot_rows_ci(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Two panels, one bar per row: mean DS and Col/km, with bootstrap 95 % intervals."""
    plt = _pyplot()
    n_rows = sum(1 for r in results["rows"] if results["rows"][r])
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 1.1 * n_rows + 3), 3.4))
    _bars(axes[0], results, "ds", "DS ↑")
    _bars(axes[1], results, "col_per_km", "Col/km ↓")
    axes[0].set_title("DS per row (95 % bootstrap CI over routes)", fontsize=9)
    axes[1].set_title("Col/km per row (95 % bootstrap CI over routes)", fontsize=9)
    try:
        return _save(fig, Path(path))
    finally:
        plt.close(fig)


def plot_stacks_ci(stacks: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """`plot_rows_ci` for several stacks: one line of two panels per ``{stack: results}``."""
    if not stacks:
        raise ValueError("plot_stacks_ci expected at least one stack's results, got none")
    plt = _pyplot()
    n_rows = max(sum(1 for r in res["rows"] if res["rows"][r]) for res in stacks.values())
    fig, axes = plt.subplots(
        len(stacks), 2, figsize=(max(7.0, 1.1 * n_rows + 3), 3.4 * len(stacks)), squeeze=False
    )
    for line, (stack, results) in zip(axes, stacks.items(), strict=True):
        _bars(line[0], results, "ds", "DS ↑")
        _bars(line[1], results, "col_per_km", "Col/km ↓")
        line[0].set_title(f"{stack}: DS per row (95 % bootstrap CI over routes)", fontsize=9)
        line[1].set_title(f"{stack}: Col/km per row (95 % bootstrap CI over routes)", fontsize=9)
    fig.tight_layout()
    try:
        return _save(fig, Path(path))
    finally:
        plt.close(fig)


def _overrides_before(rec: Mapping[str, Any], crash_step: int, horizon_ticks: int) -> bool:
    """Whether the shield overrode within ``horizon_ticks`` up to the twin's collision step."""
    intervals = (shield_episode(rec) or {}).get("intervals", [])
    return any(s <= crash_step and e > crash_step - horizon_ticks for s, e in intervals)


def avoided_collision(
    results: Mapping[str, Any], *, horizon_ticks: int | None = None
) -> tuple[str, dict, dict] | None:
    """``(shield row, shielded record, baseline record)`` of an episode where the baseline
    collided and the shielded twin (same route and seed) did not; None if there is none.

    The token shield's rows come first (`SHIELD_ROWS` order). With ``horizon_ticks``, an episode
    whose shield overrode within that horizon before the baseline's collision (the override
    plausibly avoided it) is preferred over one that merely drove differently, and among those
    one whose baseline collided no earlier than the horizon (a whole approach to show).
    """
    rows = results["rows"]
    baseline = {(r["route"], r["seed"]): r for r in rows.get("baseline", [])}
    found = []
    for row in SHIELD_ROWS:
        for rec in rows.get(row, []):
            twin = baseline.get((rec["route"], rec["seed"]))
            if twin and collision_steps(twin) and not collision_steps(rec) and rec.get("risk"):
                found.append((row, rec, twin))
    if horizon_ticks is not None:

        def rank(item: tuple[str, dict, dict]) -> int:
            crash = collision_steps(item[2])[0]
            if not _overrides_before(item[1], crash, horizon_ticks):
                return 2
            return 0 if crash >= horizon_ticks else 1

        found.sort(key=rank)  # stable: the first of each rank
    return found[0] if found else None


def frame_ticks(crash_tick: int, n_frames: int, control_hz: float, before_s: float = 2.5) -> list:
    """``n_frames`` ticks evenly over ``[crash_tick - before_s, crash_tick]`` (floored at 0)."""
    start = max(0, crash_tick - int(round(before_s * control_hz)))
    return [int(t) for t in np.linspace(start, crash_tick, n_frames).round()]


def _strip(
    fig: Any, grid: Any, frames: Any, ticks: Sequence[int], stride: int, hz: float, name: str
) -> None:
    """One line of frames: the recorded frame at or before each tick (the last one past the end)."""
    for k, tick in enumerate(ticks):
        ax = fig.add_subplot(grid[k])
        index = min(tick // stride, len(frames) - 1)
        ax.imshow(frames[index])
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"{index * stride / hz:.2f} s", fontsize=7)
        if k == 0:
            ax.set_ylabel(name, fontsize=7)


def plot_shield_episode(
    results: Mapping[str, Any],
    path: str | os.PathLike,
    *,
    control_hz: float = 20.0,
    frames: Mapping[str, Any] | None = None,
    frame_stride: int = 5,
    n_frames: int = 6,
    episode: tuple[str, dict, dict] | None = None,
    threshold: float | None = None,
) -> Path | None:
    """The shield's risk trace on an episode where it avoided the baseline's collision, with its
    overrides shaded and the baseline's collision marked; None when no episode qualifies.

    Args:
        results: a results object (its ``rows``).
        path: the PNG.
        control_hz: ticks per second.
        frames: ``{"baseline": (F, S, S, 3), "shielded": (F, S, S, 3)}`` uint8, the replayed
            episodes' frames at ``frame_stride``: two strips of ``n_frames`` frames over the 2.5 s
            before the baseline's collision go above the trace (None: the trace alone).
        frame_stride: ticks per recorded frame.
        n_frames: frames per strip.
        episode: the ``(row, shielded record, baseline record)`` to draw (default:
            `avoided_collision`).
        threshold: the shield's threshold, drawn as a line (None: not drawn).
    """
    found = episode if episode is not None else avoided_collision(results)
    if found is None:
        return None
    plt = _pyplot()
    row, rec, twin = found
    crash_step = collision_steps(twin)[0]
    trace = np.asarray(rec["risk"], dtype=np.float64)
    t = np.arange(len(trace)) / control_hz
    if frames is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.0))
        ticks: list[int] = []
    else:
        fig = plt.figure(figsize=(1.9 * n_frames + 0.6, 8.4))
        outer = fig.add_gridspec(3, 1, height_ratios=[1.0, 1.0, 1.5], hspace=0.35)
        ticks = frame_ticks(crash_step, n_frames, control_hz)
        for k, name in enumerate(("baseline", "shielded")):
            grid = outer[k].subgridspec(1, n_frames, wspace=0.05)
            label = "baseline" if name == "baseline" else ROW_LABELS.get(row, row)
            _strip(fig, grid, frames[name], ticks, frame_stride, control_hz, label)
        ax = fig.add_subplot(outer[2])
    ax.plot(t, trace, lw=1.4, label=f"{ROW_LABELS.get(row, row)}: risk")
    for k, (start, end) in enumerate((shield_episode(rec) or {}).get("intervals", [])):
        label = "shield engaged (brake)" if k == 0 else None
        ax.axvspan(start / control_hz, end / control_hz, color="orange", alpha=0.3, label=label)
    if threshold is not None:
        ax.axhline(threshold, color="grey", ls=":", lw=1.0, label=f"threshold {threshold:.3g}")
    for tick in ticks:
        ax.axvline((tick // frame_stride) * frame_stride / control_hz, color="k", ls=":", lw=0.6)
    crash_s = (crash_step + 1) / control_hz
    ax.axvline(crash_s, color="red", ls="--", lw=1.2, label=f"baseline collision ({crash_s:.2f} s)")
    if ticks:  # the frames' window, with some context either side
        ax.set_xlim(max(0.0, ticks[0] / control_hz - 1.5), min(t[-1], crash_s + 4.0) + 0.05)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("collision risk")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(
        f"{rec['route']} seed {rec['seed']}: baseline {twin['outcome']}, shielded {rec['outcome']}",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    try:
        return _save(fig, Path(path))
    finally:
        plt.close(fig)
