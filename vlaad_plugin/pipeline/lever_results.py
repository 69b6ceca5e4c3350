"""The results of `vlaad levers`: the paired tests, the table and the published file.

A lever results object (format `FORMAT`, written by `levers.measure_levers`) holds every row's
per-episode records, the reference rows of the run (named ``paper/<row>``) and, per lever cell,
its control and its paper-recipe row. Everything printed comes back from those records alone:
`lever_table` recomputes each route-paired test (`compare`), so a published file
(`publish_levers`, per-tick traces dropped) reproduces its table, and `lever_seeds.pool` can
pool several of them.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.published import DROPPED_RECORD_KEYS
from vlaad_plugin.closedloop.stats import route_means, wilcoxon_greater
from vlaad_plugin.closedloop.tables import format_p

__all__ = [
    "FORMAT",
    "PAPER",
    "compare",
    "comparisons",
    "cross_table",
    "lever_table",
    "publish_levers",
]

FORMAT = "vlaad-lever-results"
PAPER = "paper"
"""The reference rows' lever name: the run's own rows (the paper's recipe), not re-run."""
_VS_NO_TOKEN, _VS_PLACEBO = "vs no-token", "vs placebo, same lever"
_VS_BASE = "vs the lever without its last atom"


def compare(rows: Mapping[str, Sequence[Mapping[str, Any]]], a: str, b: str) -> dict[str, Any]:
    """Route-paired ``a > b`` on DS (routes both rows have)."""
    ma, mb = route_means(rows[a]), route_means(rows[b])
    shared = sorted(set(ma) & set(mb))
    if not shared:
        raise ValueError(f"rows {a!r} and {b!r} share no route")
    res = wilcoxon_greater([ma[r] for r in shared], [mb[r] for r in shared])
    return {"a": a, "b": b, "alternative": f"{a} > {b}", **res}


def comparisons(rows: Mapping[str, Any], cells: Mapping[str, Mapping[str, Any]]) -> list[dict]:
    """Every cell's tests (`compare`): vs its no-token control, vs the paper recipe's row of its
    kind, for a MIL cell vs its own lever's placebo cell and, for a combined lever whose lever
    without its last atom has the same row in ``cells`` (``pretok+selfdagger`` and ``pretok``),
    vs that cell: what the last atom adds."""
    out = []
    for cell, meta in cells.items():
        base = f"{meta['lever'].rpartition('+')[0]}/{cell.partition('/')[2]}"
        if "+" in meta["lever"] and base in cells:
            out.append({**compare(rows, cell, base), "kind": _VS_BASE})
        if meta["control"] != cell:  # (a lever's own no-token row is its own control)
            out.append({**compare(rows, cell, meta["control"]), "kind": _VS_NO_TOKEN})
        if meta["paper_row"] != cell and meta["paper_row"] in rows:
            out.append({**compare(rows, cell, meta["paper_row"]), "kind": "vs paper recipe"})
        placebo = f"{meta['lever']}/finetune_placebo"
        if meta["row"] == "mil" and placebo in cells:  # information, not one more input
            out.append({**compare(rows, cell, placebo), "kind": _VS_PLACEBO})
    return out


def publish_levers(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``results`` without the bulky per-episode keys (`DROPPED_RECORD_KEYS`) and with the
    per-epoch histories kept, compact, to ``path``."""
    if results.get("format") != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {results.get('format')!r}")
    data = dict(results)
    data["rows"] = {
        name: [{k: v for k, v in rec.items() if k not in DROPPED_RECORD_KEYS} for rec in recs]
        for name, recs in results["rows"].items()
    }
    path = Path(path)
    atomic_write_json(path, data, separators=(",", ":"), allow_nan=False)
    return path


def _movement(meta: Mapping[str, Any]) -> str:
    m = meta.get("finetune", {}).get("risk_movement")
    if not m:
        return "—"
    return f"{m['max_abs']:.3g} / {m['spread']:.3g}"


def cross_table(results: Mapping[str, Any]) -> str:
    """The tests between two lever cells that `lever_table` does not show (`comparisons`' MIL vs
    its lever's placebo, and a combined lever's cell vs its lever without the last atom), from
    the records alone; ``""`` when ``results`` has none."""
    rows = results["rows"]
    tests = [t for t in comparisons(rows, results["cells"]) if t["kind"] in (_VS_PLACEBO, _VS_BASE)]
    if not tests:
        return ""
    lines = [
        "| test | cell | against | ΔDS [95 % CI] | p (cell > against) | Col/km: cell / against |",
        "|---|---|---|---:|---:|---:|",
    ]
    for t in tests:
        a, b = aggregate(rows[t["a"]]), aggregate(rows[t["b"]])
        lo, hi = t["ci95"]
        lines.append(
            f"| {t['kind']} | {t['a']} | {t['b']} | {t['mean_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}] "
            f"| {format_p(t['p'])} | {a['col_per_km']:.3f} / {b['col_per_km']:.3f} |"
        )
    return "\n".join(lines)


def lever_table(results: Mapping[str, Any]) -> str:
    """The lever table, recomputed from the per-episode records of ``results`` alone (on the
    routes they were driven on: the run's, or fresh ones, `levers.measure_levers`): DS,
    Col/km, ΔDS vs the matching no-token row [ci95] and its one-sided Wilcoxon p, the same vs the
    paper recipe's row of that kind, and the risk weights' movement."""
    rows, cells = results["rows"], results["cells"]
    lines = [
        "| lever | row | DS | Col/km | ΔDS vs w/o [95 % CI] | p (> w/o) | ΔDS vs paper row (p) "
        "| steps | risk max Δw / spread |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    reference = results.get("reference", {})
    for name in (n for n in rows if n.startswith(f"{PAPER}/")):
        s = aggregate(rows[name])
        lines.append(
            f"| {PAPER} | {name.split('/', 1)[1]} | {s['ds']:.2f} | {s['col_per_km']:.3f} "
            f"| (the run's row) | | | | {_movement(reference.get(name, {}))} |"
        )
    for cell, meta in cells.items():
        s = aggregate(rows[cell])
        vs = "(its own checkpoint)" if meta["row"] == "baseline" else "(its own control)"
        p = ""
        if meta["control"] != cell:
            t = compare(rows, cell, meta["control"])
            vs = f"{t['mean_diff']:+.2f} [{t['ci95'][0]:+.2f}, {t['ci95'][1]:+.2f}]"
            p = format_p(t["p"])
        paper = ""
        if meta["paper_row"] != cell and meta["paper_row"] in rows:
            t = compare(rows, cell, meta["paper_row"])
            paper = f"{t['mean_diff']:+.2f} ({format_p(t['p'])})"
        steps = meta.get("finetune", {}).get("steps", "")
        lines.append(
            f"| {meta['lever']} | {meta['row']} | {s['ds']:.2f} | {s['col_per_km']:.3f} | {vs} "
            f"| {p} | {paper} | {steps} | {_movement(meta)} |"
        )
    n = len(results["routes"]) * len(results["seeds"])
    fresh = results.get("fresh_routes")
    where = (
        ""
        if fresh is None
        else (
            f"Fresh routes, seeded from {fresh} over the run's held-out configurations (the run's "
            "rows evaluated there from its checkpoints): "
        )
    )
    lines.append("")
    if results.get("orders"):  # the paper's recipe over its fine-tuning orders (`lever_seeds`)
        lines.append(where + _orders_footer(results, n))
        return "\n".join(lines)
    pipeline = results.get("pipeline_seeds")  # a pooled table (`lever_seeds.pool`)
    if pipeline:
        lines.append(
            f"{where}Pipeline seeds {', '.join(map(str, pipeline))} pooled: "
            f"{len(results['routes'])} (pipeline seed, route) pairs x {len(results['seeds'])} "
            f"seeds = {n} episodes per row; tests are paired per (pipeline seed, route) (mean DS "
            "over seeds), one-sided Wilcoxon, bootstrap ci95 over the pairs; steps and risk "
            "movement: the per-seed files."
        )
        return "\n".join(lines)
    lines.append(
        f"{where}{len(results['routes'])} routes x {len(results['seeds'])} seeds = {n} episodes "
        "per row; tests are route-paired (mean DS over seeds), one-sided Wilcoxon, bootstrap "
        "ci95 over routes. risk max Δw: the largest absolute change of any risk parameter; spread: "
        "the norm of Δ(1) - Δ(0), how far apart the token puts risk 0 and 1."
    )
    return "\n".join(lines)


def _orders_footer(results: Mapping[str, Any], n: int) -> str:
    orders, pipeline = results["orders"], results["pipeline_seeds"]
    text = (
        f"The paper's recipe at fine-tuning orders {', '.join(map(str, orders))} (seed offsets) x "
        f"pipeline seeds {', '.join(map(str, pipeline))}, {len(orders) * len(pipeline)} draws of "
        f"the fine-tune: {len(results['routes'])} (order, pipeline seed, route) pairs x "
        f"{len(results['seeds'])} seeds = {n} episodes per row; tests are paired per (order, "
        "pipeline seed, route) (mean DS over seeds), one-sided Wilcoxon, bootstrap ci95 over the "
        "pairs; steps and risk movement: the per-seed files."
    )
    rows = results["rows"]
    tests = comparisons(rows, results["cells"])
    for t in tests:
        a, b = (name.split("/", 1)[1] for name in (t["a"], t["b"]))
        if t["kind"] == _VS_PLACEBO:
            text += (
                f" {a} > {b}: ΔDS {t['mean_diff']:+.2f} [{t['ci95'][0]:+.2f}, "
                f"{t['ci95'][1]:+.2f}], p {format_p(t['p'])}."
            )
        elif t["kind"] == _VS_NO_TOKEN and a == "finetune_vlaad_mil":  # one draw vs another
            draws = _per_draw(rows[t["a"]], rows[t["b"]])
            spread = float(np.std(list(draws.values()), ddof=1)) if len(draws) > 1 else 0.0
            listed = ", ".join(f"{d} {v:+.2f}" for d, v in draws.items())
            text += f" {a} - {b} per draw: {listed} (SD {spread:.2f})."
    return text


def _per_draw(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """``{draw: mean over its routes of a's route mean DS - b's}``; a route is ``<draw>:<route>``
    (`lever_seeds.orders`)."""
    ma, mb = route_means(a), route_means(b)
    diffs: dict[str, list[float]] = {}
    for route in sorted(set(ma) & set(mb)):
        diffs.setdefault(route.rsplit(":", 1)[0], []).append(ma[route] - mb[route])
    return {draw: float(np.mean(v)) for draw, v in diffs.items()}
