"""Closed-loop reports: ``results.json``, ``results.md`` and the plots.

``results.json`` (format ``vlaad-closedloop-results``, version 1)::

    {"format": ..., "version": 1, "policy": "tfpp", "preset": "quick",
     "rows": {"baseline": [record, ...], "finetune_no_token": [...], "finetune_vlaad": [...],
              "finetune_vlaad_mil": [...]},
     "summary": {row: metrics.aggregate(records)},
     "wilcoxon": [{"a", "b", "alternative", "W", "p", "method", "n", "n_nonzero", "mean_diff",
                   "ci95", ...}],
     "ties": {"routes": [...], "episodes": [[route, seed], ...]},
     "routes": [route dicts], "seeds": [...], "config": {...}, "versions": {...},
     "timings": {...}}

Each record has at least ``route``, ``seed``, ``km``, ``route_completion`` (0-100),
``infractions`` (a list, each with a ``type``), ``infraction_penalty`` and ``driving_score``:
enough to recompute every number of the table (`recompute_summary` does; `closedloop.tables`
renders the tables from the records, and ``vlaad report`` publishes a run under docs/results/).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write, atomic_write_json
from vlaad_plugin.closedloop import tables
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.stats import route_means, ties
from vlaad_plugin.closedloop.tables import ROW_LABELS

__all__ = [
    "ROWS",
    "ROW_LABELS",
    "RECORD_KEYS",
    "FORMAT",
    "build_results",
    "write_results_json",
    "validate_results",
    "recompute_summary",
    "results_markdown",
    "plot_ds_per_route",
    "plot_risk_traces",
    "write_risk_gif",
]

FORMAT = "vlaad-closedloop-results"
ROWS = ("baseline", "finetune_no_token", "finetune_vlaad", "finetune_vlaad_mil")
RECORD_KEYS = (
    "route",
    "seed",
    "km",
    "route_completion",
    "infractions",
    "infraction_penalty",
    "driving_score",
)


def _clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def build_results(
    rows: Mapping[str, Sequence[Mapping[str, Any]]],
    wilcoxon: Sequence[Mapping[str, Any]],
    *,
    routes: Sequence[Mapping[str, Any]],
    seeds: Sequence[int],
    config: Mapping[str, Any],
    versions: Mapping[str, str],
    policy: str = "tfpp",
    preset: str = "quick",
    timings: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Assemble the results.json object (records lose their ``frames``)."""
    clean_rows = {
        name: [{k: v for k, v in r.items() if k != "frames"} for r in records]
        for name, records in rows.items()
    }
    return _clean(
        {
            "format": FORMAT,
            "version": 1,
            "policy": policy,
            "preset": preset,
            "rows": clean_rows,
            "summary": {name: aggregate(records) for name, records in clean_rows.items()},
            "wilcoxon": list(wilcoxon),
            "ties": ties(clean_rows),
            "routes": list(routes),
            "seeds": list(seeds),
            "config": dict(config),
            "versions": dict(versions),
            "timings": dict(timings or {}),
        }
    )


def validate_results(results: Mapping[str, Any]) -> None:
    """Raise ValueError naming the first schema problem of a results.json object."""
    if results.get("format") != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {results.get('format')!r}")
    rows = results.get("rows")
    if not isinstance(rows, Mapping):
        raise ValueError(f"rows: expected an object, got {type(rows).__name__}")
    missing = [r for r in ROWS if r not in rows]
    if missing:
        raise ValueError(f"rows: missing {missing}; expected all of {list(ROWS)}")
    for name, records in rows.items():
        if not isinstance(records, list) or not records:
            raise ValueError(f"rows.{name}: expected a non-empty list of records")
        for i, rec in enumerate(records):
            absent = [k for k in RECORD_KEYS if k not in rec]
            if absent:
                raise ValueError(f"rows.{name}[{i}]: missing keys {absent}")
            if not 0.0 <= float(rec["route_completion"]) <= 100.0:
                raise ValueError(
                    f"rows.{name}[{i}].route_completion: expected 0-100, got {rec['route_completion']}"
                )
            if not isinstance(rec["infractions"], list) or any(
                "type" not in inf for inf in rec["infractions"]
            ):
                raise ValueError(
                    f"rows.{name}[{i}].infractions: expected a list of dicts with 'type'"
                )
    tests = results.get("wilcoxon")
    if not isinstance(tests, list):
        raise ValueError(f"wilcoxon: expected a list, got {type(tests).__name__}")
    for i, t in enumerate(tests):
        absent = [k for k in ("a", "b", "W", "p", "n") if k not in t]
        if absent:
            raise ValueError(f"wilcoxon[{i}]: missing keys {absent}")
    for key in ("config", "versions", "seeds", "routes"):
        if key not in results:
            raise ValueError(f"{key}: missing")


def recompute_summary(results: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Recompute every table row from the per-episode records alone."""
    return {name: aggregate(records) for name, records in results["rows"].items()}


def _fmt(v: float | None, digits: int) -> str:
    return (
        "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"
    )


def results_markdown(results: Mapping[str, Any], *, command: str | None = None) -> str:
    """The results.md text: the tables (`tables.readme_tables`), the product-form IS, an honest
    verdict per comparison, per-tick and stage timings, notes and versions."""
    summary = results["summary"]
    rows = [r for r in ROWS if r in summary] + [r for r in summary if r not in ROWS]
    any_row = summary[rows[0]]
    lines = [
        f"# Closed-loop comparison ({results.get('policy', 'tfpp')} policy, preset "
        f"{results.get('preset', '?')})",
        "",
        f"{any_row['routes']} held-out routes x {len(any_row['seeds'])} evaluation seed(s) "
        f"(seeds {any_row['seeds']}) per configuration; {any_row['episodes']} episodes per row. "
        "km: total over the routes, mean over seeds; Col/km: collisions per km; RC (along the "
        "planned route), IS (CARLA LB 2.1, 1 / (1 + sum c_j n_j)) and DS = RC x IS: means over "
        "episodes. Tests: one-sided Wilcoxon signed-rank, route-paired on the mean DS over seeds "
        "(W = sum of ranks of the routes where A is better; zero differences dropped); ΔDS with a "
        "percentile bootstrap 95 % interval over routes.",
        "",
        tables.readme_tables(results).rstrip("\n"),
        "",
        "IS in the product form (LB 1.0 / 2.0): "
        + ", ".join(f"{ROW_LABELS.get(n, n)} {_fmt(summary[n].get('is_product'), 3)}" for n in rows)
        + ".",
        "",
        "## Verdict (computed from the numbers above)",
        "",
    ]
    for t in results.get("wilcoxon", []):
        a = ROW_LABELS.get(t["a"], t["a"])
        b = ROW_LABELS.get(t["b"], t["b"])
        if t["p"] < 0.05 and t["mean_diff"] > 0:
            verdict = "significantly better (p < 0.05)"
        elif t["mean_diff"] > 0:
            verdict = "higher mean DS, but not significant (p >= 0.05)"
        elif t["mean_diff"] == 0:
            verdict = "no difference"
        else:
            verdict = "lower mean DS: no improvement"
        ci = t.get("ci95")
        interval = f" (95 % CI [{ci[0]:+.2f}, {ci[1]:+.2f}])" if ci else ""
        lines.append(
            f"- {a} vs {b}: ΔDS {t['mean_diff']:+.2f}{interval} over {t['n']} routes "
            f"({t['n_nonzero']} non-zero), {verdict}."
        )
    n_routes = any_row["routes"]
    if n_routes < 6:
        lines.append(
            f"- With {n_routes} routes the smallest possible one-sided p is 1/2^{n_routes} = "
            f"{0.5**n_routes:.3f}: this run cannot show significance at 0.05; use --preset full."
        )
    lines += [
        "",
        "## Per scenario",
        "",
        "Col/km / DS of each row's episodes in each scenario (shield rows: the intervention rate "
        "there).",
        "",
        tables.scenario_table(results),
    ]
    lines += _timing_lines(results, rows)
    notes = results.get("config", {}).get("notes")
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    if command:
        lines += ["", f"Command: `{command}`"]
    versions = results.get("versions")
    if versions:
        lines += ["", "Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items())]
    return "\n".join(lines) + "\n"


def _timing_lines(results: Mapping[str, Any], rows: Sequence[str]) -> list[str]:
    """The per-tick and per-stage timing sections of results.md."""
    lines: list[str] = []
    timings = results.get("timings", {})
    per_tick = timings.get("per_tick_ms")
    if per_tick:
        lines += [
            "",
            "## Per-tick time (ms, mean over episodes)",
            "",
            "| Row | policy | token | sim step | render |",
            "|---|---:|---:|---:|---:|",
        ]
        for name in rows:
            t = per_tick.get(name)
            if t:
                lines.append(
                    f"| {ROW_LABELS.get(name, name)} | {t['policy']:.2f} | "
                    f"{t['token']:.2f} | {t['sim']:.2f} | {t['render']:.2f} |"
                )
    stages = timings.get("stages_s")
    if stages:
        lines += ["", "## Stage timings (s)", ""]
        lines += [f"- {k}: {v:.1f}" for k, v in stages.items()]
    return lines


def write_results_json(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    validate_results(results)
    path = Path(path)
    atomic_write_json(path, results, indent=1, allow_nan=False)
    return path


def _savefig(fig, path: Path) -> Path:
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, bbox_inches="tight"))


def plot_ds_per_route(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Grouped bars: mean DS over seeds per route, one bar per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in ROW_LABELS if r in results["rows"]]  # the paper's, then the diagnosis rows
    means = {r: route_means(results["rows"][r]) for r in rows}
    routes = list(means[rows[0]])
    x = np.arange(len(routes))
    width = 0.8 / len(rows)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(routes) + 2), 3.6))
    for k, r in enumerate(rows):
        ax.bar(
            x + (k - (len(rows) - 1) / 2) * width,
            [means[r].get(n, 0.0) for n in routes],
            width,
            label=f"{ROW_LABELS[r]} (mean {np.mean(list(means[r].values())):.1f})",
        )
    ax.set_xticks(x)
    ax.set_xticklabels(routes, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("driving score (mean over seeds)")
    ax.set_ylim(0, 105)
    ax.set_title("Closed-loop driving score per held-out route")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    try:
        return _savefig(fig, Path(path))
    finally:
        plt.close(fig)


def plot_risk_traces(
    traces: Mapping[str, Sequence[float]],
    frame_hz: float,
    path: str | os.PathLike,
    *,
    collision_s: float | None = None,
    title: str = "",
) -> Path:
    """Risk over time for several tokens on one episode, the collision marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.0))
    for name, trace in traces.items():
        t = np.arange(len(trace)) / frame_hz
        ax.plot(t, trace, label=name, lw=1.6)
    if collision_s is not None:
        ax.axvline(
            collision_s, color="red", ls="--", lw=1.2, label=f"collision ({collision_s:.2f} s)"
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("collision risk")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title or "Risk token on an evaluation episode", fontsize=9)
    ax.legend(fontsize=7)
    try:
        return _savefig(fig, Path(path))
    finally:
        plt.close(fig)


def write_risk_gif(
    frames: np.ndarray,
    traces: Mapping[str, Sequence[float]],
    frame_hz: float,
    path: str | os.PathLike,
    *,
    collision_frame: int | None = None,
    scale: int = 2,
) -> Path:
    """An animated GIF of an episode's frames with each token's risk written on them."""
    from PIL import Image, ImageDraw

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames: expected (F, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    images = []
    for i, f in enumerate(frames):
        img = Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
        draw = ImageDraw.Draw(img)
        y = 2
        for name, trace in traces.items():
            if i < len(trace):
                risk = float(trace[i])
                draw.rectangle(
                    [2, y, 2 + int(60 * risk), y + 8], fill=(255, int(255 * (1 - risk)), 0)
                )
                draw.text((66, y - 2), f"{name} {risk:.2f}", fill=(0, 0, 0))
                y += 12
        if collision_frame is not None and i >= collision_frame:
            draw.text((2, img.height - 12), "COLLISION", fill=(255, 0, 0))
        draw.text((img.width - 48, img.height - 12), f"{i / frame_hz:5.2f}s", fill=(0, 0, 0))
        images.append(img)
    return atomic_write(
        path,
        lambda tmp: images[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=int(1000 / frame_hz),
            loop=0,
        ),
    )
