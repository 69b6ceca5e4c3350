"""Figures of issue 15: every row's DS and Col/km with bootstrap intervals, and one episode where
a shield avoided the collision its unshielded twin had (the shield's risk trace and overrides).

Both are drawn from a results object's per-episode records (`report.build_results`), so they
can be redrawn from any results.json that keeps the records' ``risk`` traces.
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

__all__ = ["avoided_collision", "plot_rows_ci", "plot_shield_episode", "row_intervals"]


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


def plot_rows_ci(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Two panels, one bar per row: mean DS and Col/km, with bootstrap 95 % intervals."""
    import matplotlib  # the [plots] extra, imported on use

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in results["rows"] if results["rows"][r]]
    stats = {r: row_intervals(results["rows"][r]) for r in rows}
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 1.1 * len(rows) + 3), 3.4))
    x = np.arange(len(rows))
    for ax, key, label in ((axes[0], "ds", "DS ↑"), (axes[1], "col_per_km", "Col/km ↓")):
        mean = np.array([stats[r][key] for r in rows])
        lo = np.array([stats[r][f"{key}_ci95"][0] for r in rows])
        hi = np.array([stats[r][f"{key}_ci95"][1] for r in rows])
        err = np.stack([np.clip(mean - lo, 0, None), np.clip(hi - mean, 0, None)])
        ax.bar(x, mean, yerr=np.nan_to_num(err), capsize=3, color="tab:blue", alpha=0.8)
        ax.set_xticks(x)
        ax.set_xticklabels(
            [ROW_LABELS.get(r, r) for r in rows], rotation=40, ha="right", fontsize=7
        )
        ax.set_ylabel(label)
    axes[0].set_title("DS per row (95 % bootstrap CI over routes)", fontsize=9)
    axes[1].set_title("Col/km per row (95 % bootstrap CI over routes)", fontsize=9)
    try:
        return _save(fig, Path(path))
    finally:
        plt.close(fig)


def avoided_collision(results: Mapping[str, Any]) -> tuple[str, dict, dict] | None:
    """``(shield row, shielded record, baseline record)`` of the first episode where the baseline
    collided and the shielded twin (same route and seed) did not; None if there is none."""
    rows = results["rows"]
    baseline = {(r["route"], r["seed"]): r for r in rows.get("baseline", [])}
    for row in SHIELD_ROWS:
        for rec in rows.get(row, []):
            twin = baseline.get((rec["route"], rec["seed"]))
            if twin and collision_steps(twin) and not collision_steps(rec) and rec.get("risk"):
                return row, rec, twin
    return None


def plot_shield_episode(
    results: Mapping[str, Any], path: str | os.PathLike, *, control_hz: float = 20.0
) -> Path | None:
    """The shield's risk trace on an episode where it avoided the baseline's collision, with its
    overrides shaded and the baseline's collision marked; None when no episode qualifies."""
    found = avoided_collision(results)
    if found is None:
        return None
    import matplotlib  # the [plots] extra, imported on use

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    row, rec, twin = found
    trace = np.asarray(rec["risk"], dtype=np.float64)
    t = np.arange(len(trace)) / control_hz
    fig, ax = plt.subplots(figsize=(6.4, 3.0))
    ax.plot(t, trace, lw=1.4, label=f"{ROW_LABELS.get(row, row)}: risk")
    for k, (start, end) in enumerate((shield_episode(rec) or {}).get("intervals", [])):
        label = "shield engaged (brake)" if k == 0 else None
        ax.axvspan(start / control_hz, end / control_hz, color="orange", alpha=0.3, label=label)
    crash_s = (collision_steps(twin)[0] + 1) / control_hz
    ax.axvline(crash_s, color="red", ls="--", lw=1.2, label=f"baseline collision ({crash_s:.2f} s)")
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
