"""`vlaad demo` runs that differ only in their pipeline seed, pooled into one comparison.

One run gives each row its routes x episode seeds (20 x 5 in the quick preset), all from one
pretrained checkpoint, one collection and one scorer; its tests say nothing about another
pipeline seed. `pool` takes runs
that share the policy, the preset, the evaluation routes and the episode seeds and differ in
``config.seed`` (the pipeline seed: collection, scorers, demonstrations, pretraining and
fine-tuning) and gives, over the rows every run has:

- per run: its command, seed, every row's table figures (`report.recompute_summary`) and its
  route-paired tests (`stats.compare_rows`);
- pooled: each route of each run is its own pairing unit (``s<seed>:<route>``, the mean over
  the episode seeds), so the table figures and intervals (`figures.row_intervals`) and the
  one-sided Wilcoxon tests run over runs x routes pairs; nothing is averaged across runs before
  a test, and a route of one run is never paired with another run's.

`seeds_table` prints both; ``benchmarks/summarize_pipeline_seeds.py`` writes the file (format
`FORMAT`) and the README's test recomputes it from the runs' published results.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from vlaad_plugin.closedloop.figures import row_intervals
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.report import recompute_summary
from vlaad_plugin.closedloop.stats import compare_rows
from vlaad_plugin.closedloop.tables import ROW_LABELS, SHORT_LABELS, format_p, shield_summaries

__all__ = ["FORMAT", "check_comparable", "pool", "pooled_rows", "seeds_table", "shared_rows"]

FORMAT = "vlaad-pipeline-seeds"
FIGURES = ("km", "col_per_km", "rc", "is", "ds", "collisions", "episodes", "infractions")
POOLED_FIGURES = FIGURES[1:]  # a pooled row's km would add up the runs' per-seed kilometres
SHIELD_FIGURES = (
    "threshold",
    "ticks",
    "interventions",
    "intervention_rate",
    "paired_ticks",
    "paired_intervention_rate",
    "false_intervention_rate",
)

Results = Mapping[str, Any]


def _route_names(results: Results) -> list[str]:
    return sorted(str(r["name"]) for r in results["routes"])


def _control_hz(results: Results) -> Any:
    return ((results.get("config") or {}).get("rollout") or {}).get("control_hz")


def check_comparable(runs: Sequence[Results]) -> None:
    """``ValueError`` unless there are two runs or more, they share policy, preset, routes,
    episode seeds and control rate, and each has its own pipeline seed."""
    if len(runs) < 2:
        raise ValueError(f"expected the results of at least two pipeline seeds, got {len(runs)}")
    seeds = [r["config"].get("seed") for r in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"expected one run per pipeline seed, got seeds {seeds}")
    first = runs[0]
    for i, run in enumerate(runs[1:], start=1):
        for key in ("policy", "preset", "seeds"):
            if run[key] != first[key]:
                raise ValueError(f"run {i}: {key} {run[key]!r} differs from run 0's {first[key]!r}")
        if _route_names(run) != _route_names(first):
            raise ValueError(f"run {i}: its evaluation routes differ from run 0's")
        if _control_hz(run) != _control_hz(first):
            raise ValueError(
                f"run {i}: control rate {_control_hz(run)!r} differs from run 0's "
                f"{_control_hz(first)!r}"
            )


def shared_rows(runs: Sequence[Results]) -> list[str]:
    """The rows every run has, in the first run's order (a row some runs lack is left out)."""
    return [name for name in runs[0]["rows"] if all(name in run["rows"] for run in runs)]


def pooled_rows(runs: Sequence[Results], names: Sequence[str]) -> dict[str, list[dict[str, Any]]]:
    """Each named row's episode records of all runs, each route renamed ``s<seed>:<route>``."""
    rows: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    for run in runs:
        tag = f"s{run['config']['seed']}:"
        for name in names:
            rows[name].extend({**r, "route": tag + str(r["route"])} for r in run["rows"][name])
    return rows


def _shields(results: Results, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    summaries = shield_summaries({**results, "rows": {n: results["rows"][n] for n in names}})
    return {row: {k: s[k] for k in SHIELD_FIGURES} for row, s in summaries.items()}


def pool(runs: Sequence[Results], sources: Sequence[str]) -> dict[str, Any]:
    """The pooled comparison of ``runs`` (``sources``: where each was read from, recorded)."""
    check_comparable(runs)
    if len(sources) != len(runs):
        raise ValueError(f"expected one source per run, got {len(sources)} for {len(runs)}")
    names = shared_rows(runs)
    per_run = []
    for source, run in zip(sources, runs, strict=True):
        summary = recompute_summary(run)
        per_run.append({
            "results": str(source),
            "seed": run["config"]["seed"],
            "command": run["config"].get("command"),
            "rows": {name: {k: summary[name][k] for k in FIGURES} for name in names},
            "wilcoxon": compare_rows({name: run["rows"][name] for name in names}),
            "shields": _shields(run, names),
        })  # fmt: skip
    rows = pooled_rows(runs, names)
    together = {"rows": rows, "config": {"rollout": {"control_hz": _control_hz(runs[0])}}}
    return {
        "format": FORMAT,
        "policy": runs[0]["policy"],
        "preset": runs[0]["preset"],
        "episode_seeds": list(runs[0]["seeds"]),
        "routes": _route_names(runs[0]),
        "versions": dict(runs[0]["versions"]),
        "runs": per_run,
        "pooled": {
            "unit": "(pipeline seed, route) pairs, each the mean over the episode seeds",
            "rows_left_out": sorted({n for run in runs for n in run["rows"]} - set(names)),
            "rows": {
                name: {
                    **{k: v for k, v in aggregate(records).items() if k in POOLED_FIGURES},
                    **row_intervals(records),
                }
                for name, records in rows.items()
            },  # fmt: skip
            "wilcoxon": compare_rows(rows),
            "shields": _shields(together, names),
        },
    }


def seeds_table(doc: Mapping[str, Any]) -> str:
    """Per run and pooled: DS / Col/km of every pooled row, then the route-paired tests."""
    runs, pooled = doc["runs"], doc["pooled"]
    head = " | ".join(f"seed {r['seed']}" for r in runs)
    align = "|---|" + "---:|" * (len(runs) + 1)
    lines = [f"| DS / Col/km | {head} | pooled, 95 % CI |", align]
    for name, p in pooled["rows"].items():
        cells = [f"{r['rows'][name]['ds']:.2f} / {r['rows'][name]['col_per_km']:.2f}" for r in runs]
        (lo, hi), (clo, chi) = p["ds_ci95"], p["col_per_km_ci95"]
        cells.append(
            f"{p['ds']:.2f} [{lo:.2f}, {hi:.2f}] / {p['col_per_km']:.2f} [{clo:.2f}, {chi:.2f}]"
        )
        lines.append(f"| {ROW_LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    lines += ["", f"| ΔDS, one-sided (p) | {head} | pooled: ΔDS, 95 % CI, pairs, W, p |", align]
    for i, test in enumerate(pooled["wilcoxon"]):
        cells = [
            f"{r['wilcoxon'][i]['mean_diff']:+.2f} ({format_p(r['wilcoxon'][i]['p'])})"
            for r in runs
        ]
        lo, hi = test["ci95"]
        cells.append(
            f"{test['mean_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}], {test['n']}, {test['W']:.0f}, "
            f"{format_p(test['p'])} ({test['method']})"
        )
        a, b = SHORT_LABELS.get(test["a"], test["a"]), SHORT_LABELS.get(test["b"], test["b"])
        lines.append(f"| {a} > {b} | " + " | ".join(cells) + " |")
    if pooled["shields"]:
        lines += [
            "",
            f"| shield: threshold, overrides (paired), Col/km vs baseline | {head} | pooled |",
            align,
        ]
        for name, p in pooled["shields"].items():
            cells = [
                f"{_threshold(r['shields'][name])}, {_overrides(r['shields'][name])}, "
                f"{_col_change(r['rows'], name)}"
                for r in runs
            ]
            cells.append(f"{_overrides(p)}, {_col_change(pooled['rows'], name)}")
            lines.append(f"| {ROW_LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _threshold(s: Mapping[str, Any]) -> str:
    return "n/a" if s["threshold"] is None else f"{s['threshold']:.3f}"


def _overrides(s: Mapping[str, Any]) -> str:
    return f"{100 * s['intervention_rate']:.1f} % ({100 * s['paired_intervention_rate']:.1f} %)"


def _col_change(rows: Mapping[str, Mapping[str, Any]], name: str) -> str:
    base = rows.get("baseline", {}).get("col_per_km")
    if not base:
        return "n/a"
    return f"{100 * (rows[name]['col_per_km'] / base - 1):+.0f} %"
