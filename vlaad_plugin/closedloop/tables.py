"""The closed-loop tables, as Markdown: the method table, the Wilcoxon table, ties, open loop.

One definition serves ``results.md``, ``vlaad report`` and the README (whose tables
``tests/test_readme_figures.py`` regenerates from ``docs/results/*.json``). Every cell is computed
from the per-episode records of a results object: `metrics.aggregate` for the method table and
`stats.compare_rows` for the tests, so a table cannot drift from the records it summarises.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vlaad_plugin.closedloop.metrics import aggregate, scenario_of
from vlaad_plugin.closedloop.shield_metrics import (
    first_contact_s,
    horizon_ticks,
    intervention_summary,
    shield_episode,
)
from vlaad_plugin.closedloop.stats import compare_rows, ties
from vlaad_plugin.rates import DEFAULT_RATES

__all__ = [
    "DIAGNOSIS_ROWS",
    "ROW_LABELS",
    "SHIELD_ROWS",
    "SHORT_LABELS",
    "format_p",
    "method_table",
    "onset_line",
    "open_loop_line",
    "readme_tables",
    "scenario_table",
    "shield_summaries",
    "shield_table",
    "ties_line",
    "warning_line",
    "wilcoxon_table",
]

# The optional diagnosis rows (issue 15) and the risk each one gets: "oracle" (privileged, from the
# simulator's state), "placebo" (another episode's VLAAD-MIL risk), "token" (the VLAAD-MIL token).
DIAGNOSIS_ROWS = {
    "finetune_oracle": "oracle",
    "finetune_placebo": "placebo",
    "baseline_shield": "token",
    "baseline_oracle_shield": "oracle",
}
SHIELD_ROWS = ("baseline_shield", "baseline_oracle_shield")
"""The diagnosis rows that drive the pretrained policy behind a risk shield."""
ROW_LABELS = {
    "baseline": "pretrained (baseline)",
    "finetune_no_token": "fine-tuned 5 ep, w/o VLAAD",
    "finetune_vlaad": "fine-tuned 5 ep, w/ VLAAD",
    "finetune_vlaad_mil": "fine-tuned 5 ep, w/ VLAAD-MIL",
    "finetune_oracle": "fine-tuned 5 ep, w/ oracle risk",
    "finetune_placebo": "fine-tuned 5 ep, w/ placebo risk",
    "baseline_shield": "pretrained + shield (VLAAD-MIL)",
    "baseline_oracle_shield": "pretrained + shield (oracle)",
}
SHORT_LABELS = {
    "baseline": "baseline",
    "finetune_no_token": "w/o VLAAD",
    "finetune_vlaad": "VLAAD",
    "finetune_vlaad_mil": "VLAAD-MIL",
    "finetune_oracle": "oracle",
    "finetune_placebo": "placebo",
    "baseline_shield": "shield",
    "baseline_oracle_shield": "oracle shield",
}


def _fmt(v: float | None, digits: int) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def format_p(p: float) -> str:
    """A p-value as the tables print it (``< 0.001`` below that)."""
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _control_hz(results: Mapping[str, Any]) -> float:
    """The rollout's control rate (the default rate in results written before it was kept)."""
    rollout = (results.get("config") or {}).get("rollout") or {}
    return float(rollout.get("control_hz", DEFAULT_RATES.control_hz))


def _rows(results: Mapping[str, Any]) -> Mapping[str, Sequence[Mapping[str, Any]]]:
    rows = results.get("rows")
    if not isinstance(rows, Mapping) or not rows:
        raise ValueError("results: expected 'rows' with per-episode records, got none")
    return rows


def method_table(results: Mapping[str, Any]) -> str:
    """The paper's Table 4 columns, one line per row, recomputed from the records."""
    lines = [
        "| Method | km ↑ | Col/km ↓ | RC ↑ | IS ↑ | DS ↑ |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, records in _rows(results).items():
        s = aggregate(list(records))
        lines.append(
            f"| {ROW_LABELS.get(name, name)} | {_fmt(s['km'], 3)} | {_fmt(s['col_per_km'], 3)} | "
            f"{_fmt(s['rc'], 2)} | {_fmt(s['is'], 3)} | {_fmt(s['ds'], 2)} |"
        )
    return "\n".join(lines)


def wilcoxon_table(results: Mapping[str, Any]) -> str:
    """One line per route-paired comparison: n routes (non-zero pairs), ΔDS with its bootstrap
    95 % interval, W, the one-sided p and how p was computed; recomputed from the records."""
    lines = [
        "| comparison (one-sided) | routes (non-zero) | ΔDS | 95 % CI of ΔDS | W | p | p method |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for t in compare_rows(_rows(results)):
        a, b = SHORT_LABELS.get(t["a"], t["a"]), SHORT_LABELS.get(t["b"], t["b"])
        lo, hi = t["ci95"]
        lines.append(
            f"| {a} > {b} | {t['n']} ({t['n_nonzero']}) | {t['mean_diff']:+.2f} | "
            f"[{lo:+.2f}, {hi:+.2f}] | {t['W']:g} | {format_p(t['p'])} | {t['method']} |"
        )
    return "\n".join(lines)


def shield_summaries(results: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Each shield row's interventions, recomputed from the records: `intervention_summary`
    against the baseline row's twin episodes, plus ``threshold``, the one the run calibrated on
    its training configurations (None where the results record none, e.g. pooled runs)."""
    rows = _rows(results)
    config = results.get("config") or {}
    chosen = ((config.get("diagnosis") or {}).get("shield_calibration")) or {}
    horizon = horizon_ticks(_control_hz(results))
    return {
        row: {
            "threshold": (chosen.get(DIAGNOSIS_ROWS[row]) or {}).get("used"),
            **intervention_summary(rows[row], rows.get("baseline"), horizon),
        }
        for row in SHIELD_ROWS
        if row in rows
    }


def scenario_table(*results: Mapping[str, Any]) -> str:
    """Col/km and DS of every row per scenario (the route configuration's scenario, its variant
    dropped), recomputed from the records with `metrics.aggregate`; a shield row's cell adds its
    intervention rate there (interventions / ticks of that scenario's episodes; a sweep's rows
    ``ROW@T`` too). Several results
    (the same rows in each) are pooled: their episodes together."""
    names = [list(_rows(r)) for r in results]
    if not names or any(n != names[0] for n in names):
        raise ValueError(f"scenario_table: expected results with the same rows, got {names}")
    rows = {row: [rec for r in results for rec in r["rows"][row]] for row in names[0]}
    scenarios = sorted({scenario_of(rec) for recs in rows.values() for rec in recs})
    lines = [
        "| row | " + " | ".join(scenarios) + " |",
        "|---|" + "---:|" * len(scenarios),
    ]
    for row, records in rows.items():
        cells = []
        for scenario in scenarios:
            # [episodes of the row in this scenario]
            mine = [r for r in records if scenario_of(r) == scenario]
            if not mine:
                cells.append("–")
                continue
            a = aggregate(mine)
            cell = f"{_fmt(a['col_per_km'], 1)} / {_fmt(a['ds'], 1)}"
            if row.partition("[")[0].partition("@")[0] in SHIELD_ROWS:  # also "ROW@T", "ROW[a]"
                logs = [shield_episode(r) for r in mine]
                if None in logs:
                    raise ValueError(f"scenario_table: a {row} episode has no shield log")
                ticks = sum(int(log["ticks"]) for log in logs)
                overridden = sum(int(log["interventions"]) for log in logs)
                cell += f" ({_fmt(100 * overridden / ticks if ticks else None, 0)} %)"
            cells.append(cell)
        lines.append(f"| {_row_label(row)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _row_label(row: str) -> str:
    """A row's label; a sweep's ``"ROW@T"`` is ROW's label "at T", and a row gated on some
    scenarios (`scenario_gate.gate_label`: ``"ROW[a+b]"``) adds "on a, b"."""
    name, bracket, gated = row.partition("[")
    base, at, threshold = name.partition("@")
    label = ROW_LABELS.get(base, base)
    label = f"{label} at {threshold}" if at else label
    return f"{label} on {', '.join(gated.rstrip(']').split('+'))}" if bracket else label


def shield_table(results: Mapping[str, Any]) -> str | None:
    """The shield rows' interventions (`shield_summaries`; None without shield rows): the
    threshold (chosen on training configurations), the intervention rate (ticks overridden)
    and the false interventions (overrides with no collision within the horizon in the baseline
    row's twin episode; `vlaad_plugin.closedloop.shield_metrics`)."""
    summaries = shield_summaries(results)
    if not summaries:
        return None
    lines = [
        "| shield | threshold | intervention rate | false interventions | episodes overridden "
        "(no baseline collision) |",
        "|---|---:|---:|---:|---:|",
    ]
    for row, s in summaries.items():
        lines.append(
            f"| {ROW_LABELS.get(row, row)} | {_fmt(s['threshold'], 3)} | "
            f"{100 * s['intervention_rate']:.1f} % | {s['false_interventions']} of "
            f"{s['interventions']} ({100 * s['false_intervention_rate']:.0f} %) | "
            f"{s['episodes_with_interventions']} ({100 * s['false_episode_rate']:.0f} %) |"
        )
    return "\n".join(lines)


def warning_line(results: Mapping[str, Any]) -> str | None:
    """Each shield risk's closed-loop warning, as the diagnosis stage recorded it (None when it
    did not): the per-tick AUC against "a collision within the horizon" on the calibration
    episodes and on the shield row's own evaluation episodes, and (when recorded) the AUC over
    same-tick pairs and the episode clock's own AUC
    (`vlaad_plugin.closedloop.shield_metrics.warning_summary`; the traces are not published)."""
    diagnosis = (results.get("config") or {}).get("diagnosis") or {}
    calibration = diagnosis.get("shield_calibration") or {}
    evaluation = diagnosis.get("shield") or {}
    parts = []
    for row in SHIELD_ROWS:
        kind = DIAGNOSIS_ROWS[row]
        cal = (calibration.get(kind) or {}).get("warning")
        ev = (evaluation.get(row) or {}).get("warning")
        if cal is None and ev is None:
            continue
        label = "VLAAD-MIL token" if kind == "token" else kind
        cells = []
        for where, w in (("calibration", cal), ("evaluation", ev)):
            if w is not None:
                matched = ""  # recorded since the tick-matched AUC exists
                if "auc_tick_matched" in w:
                    matched = (
                        f"; same-tick pairs {_fmt(w['auc_tick_matched'], 3)}, the episode clock "
                        f"alone {_fmt(w['auc_clock'], 3)}"
                    )
                cells.append(
                    f"{_fmt(w['auc'], 3)} on the {where} episodes ({w['positives']} of "
                    f"{w['ticks']} ticks positive, AP {_fmt(w['ap'], 3)}{matched})"
                )
        parts.append(f"{label} " + ", ".join(cells))
    if not parts:
        return None
    horizon = calibration.get("horizon_s")
    within = f"within {float(horizon):g} s" if horizon is not None else "within the horizon"
    return (
        f"Closed-loop warning (per-tick AUC of the shield's risk against a collision {within}; "
        "0.5 is chance): " + "; ".join(parts) + "."
    )


def onset_line(results: Mapping[str, Any], row: str = "baseline") -> str | None:
    """When ``row``'s episodes first make contact (quartiles of the time from the start, from
    the records), which bounds what any warning can do: a risk read off a window of past frames
    has less than that window of driving to go on. None without the row or a contact."""
    records = _rows(results).get(row)
    if not records:
        return None
    first = first_contact_s(records, _control_hz(results))
    if not first:
        return None
    q1, q2, q3 = (float(q) for q in np.quantile(first, [0.25, 0.5, 0.75]))
    return (
        f"First contacts ({SHORT_LABELS.get(row, row)} row): {len(first)} of {len(records)} "
        f"episodes, at {q1:.1f} / {q2:.1f} / {q3:.1f} s after the start (quartiles)."
    )


def ties_line(results: Mapping[str, Any]) -> str:
    """How many routes and episodes every row scored the same DS on (they cannot discriminate)."""
    rows = _rows(results)
    tied = ties(rows)
    n_routes = len({str(r["route"]) for r in next(iter(rows.values()))})
    n_episodes = len(next(iter(rows.values())))
    names = ", ".join(f"`{r}`" for r in tied["routes"]) if tied["routes"] else "none"
    return (
        f"All {len(rows)} rows tie on {len(tied['routes'])} of {n_routes} routes (mean DS over "
        f"seeds; {names}) and on {len(tied['episodes'])} of {n_episodes} episodes."
    )


def open_loop_line(results: Mapping[str, Any]) -> str | None:
    """The scorers' open-loop AUC, each with the split it is computed on and that split's
    number of collision *events* (distinct collisions, not clips or re-cuts); None if absent."""
    open_loop = (results.get("config") or {}).get("open_loop") or {}
    parts = []
    for name, label in (("vlaad_mil", "VLAAD-MIL"), ("vlaad", "VLAAD")):
        m = open_loop.get(name) or {}
        if m.get("auc") is None:
            continue
        counts = m.get("split_counts") or {}
        events = counts.get("collision_events")
        where = f"{m.get('split', '?')} split"
        if events is not None:
            where += (
                f": {counts.get('clips')} clips, {counts.get('collision_clips')} collision clips "
                f"from {events} collision events"
            )
        parts.append(f"{label} AUC {_fmt(m['auc'], 3)} ({where})")
    return ("Open loop: " + "; ".join(parts) + ".") if parts else None


def readme_tables(results: Mapping[str, Any]) -> str:
    """The method table, the Wilcoxon table, the shield table and warning line (with shield
    rows), the baseline's first contacts, the ties line and the open-loop line (when the run
    recorded one), as the README shows them."""
    parts = [method_table(results), wilcoxon_table(results)]
    shields = shield_table(results)
    if shields is not None:
        parts.append(shields)
    for line in (warning_line(results), onset_line(results)):
        if line is not None:
            parts.append(line)
    parts.append(ties_line(results))
    line = open_loop_line(results)
    return "\n\n".join(parts if line is None else [*parts, line]) + "\n"
