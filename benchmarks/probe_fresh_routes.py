"""Do a run's shield rows hold on routes nobody has seen? The same shields on fresh routes.

    ./run python benchmarks/probe_fresh_routes.py RUN --seed-base N
        [--rows baseline_oracle_shield,baseline_shield] [--workers 2] [--out F.json]
    ./run python benchmarks/probe_fresh_routes.py RUN --seed-base N --sweep 0.8,0.9 [--out F.json]
        [--oracle model:lookahead,period_ticks:5] [--hold TICKS] [--action brake]
        [--policy finetune_no_token]
    ./run python benchmarks/probe_fresh_routes.py --table LABEL=F.json [LABEL=F.json ...] [--pool]
        [--scenarios] [--gate motorway+roundabout] [--gate-by road|scenario]
    ./run python benchmarks/probe_fresh_routes.py --table LABEL=F.json [LABEL=F.json ...]
        --choose-gate 0.1 [--gate-by road|scenario]

RUN is a finished `vlaad demo` run directory (any stack) with shield rows. Its pretrained policy,
alone and behind each shield row (the threshold the run calibrated on the training
configurations, its minimum hold, its safe action, its VLAAD-MIL scorer for the token shield),
drives the run's held-out configurations on ``n_routes`` routes seeded from ``N`` on
(`closedloop.routes.make_routes`), with the run's evaluation seeds. Nothing is chosen again:
the thresholds come from results.json, so the fresh routes test them as they were. Printed: each
row's Col/km and DS, the shields' intervention rates, and route-paired one-sided Wilcoxon tests
of each shield row against the baseline.

With ``--sweep T1,T2,...`` each shield row is driven at every one of those thresholds instead
(rows ``ROW@T``): the curve of overrides against collisions that a threshold moves along. A
sweep characterises; it chooses nothing (the rows' thresholds stay the calibrated ones).

The oracle shield reads the oracle its run calibrated (``vlaad demo --shield-oracle``). With
``--oracle KEY:VALUE,...`` it reads an oracle with those `vlaad_plugin.sim.oracle.OracleConfig`
fields instead (e.g. ``model:lookahead,period_ticks:5``); unless that is the run's own, the
thresholds then come from ``--sweep``, since the run calibrated none for it. ``--hold TICKS``
and ``--action NAME`` (a `vlaad_plugin.adapters.shield.SAFE_ACTIONS` name) change the shields'
minimum hold and safe action the same way, with ``--sweep`` (the brake filter, for one, is
asked on every tick and holds one: ``--oracle model:brake,horizon_s:6,proposal:true --hold 1``).
``--policy finetune_no_token`` puts the run's fine-tune without the token in the pretrained
policy's place, alone and behind every shield (with ``--sweep``): does a better agent need
fewer overrides?

With ``--pool``, the ``--table`` files that share a label are one line per shield row: runs of
one stack at different pipeline seeds on the same fresh routes, each (pipeline seed, route) its
own pair as in `vlaad_plugin.closedloop.seeds` (the overrides over the pooled ticks; each run
keeps the threshold it calibrated, so the line has none, unless all share it, as sweeps do).
With ``--scenarios``, the ``--table`` files that share a label are one per-scenario table
instead (`vlaad_plugin.closedloop.tables.scenario_table` of their episodes together: Col/km /
DS per row and scenario, and the share of each shield row's ticks overridden there).

With ``--gate a+b``, each file's shield rows are switched on only on road types ``a`` and ``b``
(rows ``ROW[a+b]``, `vlaad_plugin.closedloop.scenario_gate.gate`: the shield row's episodes
there, the baseline's elsewhere; exact, since each episode is its own simulation), before any
of the tables above; ``--gate-by scenario`` names scenarios instead (privileged: a blocked
motorway is its own scenario). ``--choose-gate BUDGET`` prints, per label (its files pooled) and
shield row, the gate with the fewest collisions per km whose overrides fit the budget, chosen on
those files (`scenario_gate.choose_gate`), and the next best: choose on one set of routes, then
``--gate`` it on another.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vlaad_plugin import recipes
from vlaad_plugin.adapters.shield import SAFE_ACTIONS
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.published import add_probe_arguments, print_labelled_table, write_probe
from vlaad_plugin.closedloop.report import FORMAT as RESULTS_FORMAT
from vlaad_plugin.closedloop.rollout import RolloutConfig, evaluate
from vlaad_plugin.closedloop.routes import ROUTE_SEED_BASE, make_routes
from vlaad_plugin.closedloop.scenario_gate import GATE_KEYS, choose_gate, gate, gate_label
from vlaad_plugin.closedloop.seeds import pooled_rows
from vlaad_plugin.closedloop.shield_metrics import horizon_ticks, intervention_summary
from vlaad_plugin.closedloop.stats import compare_rows
from vlaad_plugin.closedloop.tables import ROW_LABELS, format_p, scenario_table
from vlaad_plugin.pipeline.diagnosis import DiagnosisConfig, shield_factory
from vlaad_plugin.pipeline.report import git_head
from vlaad_plugin.recipes.diagnosis import SHIELD_ROWS
from vlaad_plugin.sim.oracle import oracle_pairs

AGENT_POLICIES = ("pretrained", "finetune_no_token")
"""The run's policies a probe can shield (``--policy``): those without a risk input."""


def probe(
    run: Path,
    seed_base: int,
    rows: Sequence[str],
    workers: int,
    progress: bool = True,
    sweep: Sequence[float] = (),
    oracle: tuple[tuple[str, Any], ...] | None = None,
    hold_ticks: int | None = None,
    action: str | None = None,
    policy: str = "pretrained",
) -> dict[str, Any]:
    if policy not in AGENT_POLICIES:
        raise ValueError(f"--policy: expected one of {list(AGENT_POLICIES)}, got {policy!r}")
    if policy != "pretrained" and not sweep:
        raise ValueError(
            f"--policy: the run calibrated its thresholds behind the pretrained policy; give the "
            f"thresholds to drive {policy} with --sweep"
        )
    results = json.loads((run / "results.json").read_text())
    recipe = recipes.get(results["policy"])
    config = results["config"]
    kinds = dict(SHIELD_ROWS)
    unknown = [r for r in rows if r not in kinds or r not in results["rows"]]
    if unknown:
        raise SystemExit(f"{run}: no shield row(s) {unknown} (shield rows: {list(kinds)})")
    calibration = config["diagnosis"]["shield_calibration"]
    shield = DiagnosisConfig.from_dict(calibration["config"])  # hold, safe action, oracle
    for flag, field, value in (
        ("--hold", "shield_min_hold_ticks", hold_ticks),
        ("--action", "shield_action", action),
    ):
        if value is not None and value != getattr(shield, field):
            if not sweep:
                raise ValueError(
                    f"{flag}: the run calibrated its thresholds with {field}="
                    f"{getattr(shield, field)!r}; give the thresholds to drive with --sweep"
                )
            shield = dataclasses.replace(shield, **{field: value})
    own = shield.oracle()  # the oracle it calibrated
    if oracle is None:
        oracle = own
    elif oracle != own and not sweep and any(kinds[r] == "oracle" for r in rows):
        raise ValueError(
            "--oracle: the run calibrated its oracle shield's threshold for another oracle "
            f"({dict(own) or 'constant velocity'}); give the thresholds to drive with --sweep"
        )
    agent = run / f"policies{recipe.dir_suffix}" / policy
    base = recipe.agent_factory(str(agent.resolve()), None)
    mil = str((run / "scorers" / "vlaad_mil").resolve())
    factories: dict[str, Any] = {"baseline": base}
    thresholds = {}
    for row in rows:
        kind = kinds[row]
        # the calibrated threshold, or (a sweep) each given one as its own row "ROW@T"
        chosen = {f"{row}@{t:g}": float(t) for t in sweep} or {row: calibration[kind]["used"]}
        for name, threshold in chosen.items():
            thresholds[name] = float(threshold)
            factories[name] = shield_factory(base, kind, threshold, mil, shield, oracle)
    preset = config["preset"]
    routes = make_routes(
        config["held_out_configs"],
        preset["n_routes"],
        duration_s=preset["route_seconds"],
        seed_base=seed_base,
    )
    rollout = RolloutConfig.from_dict(config["rollout"])
    records = evaluate(
        factories, routes, results["seeds"], rollout, workers=workers, progress=progress
    )
    return {
        "run": str(run),
        "pipeline_seed": config["seed"],
        "seed_base": seed_base,
        "routes": [r.to_dict() for r in routes],
        "seeds": results["seeds"],
        "policy": policy,
        "safe_action": shield.shield_action,
        "oracle": dict(oracle),
        "min_hold_ticks": shield.shield_min_hold_ticks,
        "thresholds": thresholds,
        "command": config["command"],
        "versions": results["versions"],
        "git_head": git_head(),
        **summarize(records, list(thresholds), horizon_ticks(rollout.control_hz)),
        "records": {
            name: [{k: v for k, v in r.items() if k != "risk"} for r in recs]
            for name, recs in records.items()
        },
    }


def own_routes(results: dict[str, Any]) -> dict[str, Any]:
    """A demo run's results as the probe of its own evaluation routes (what `probe` drives at the
    run's route seeds, episode for episode): its baseline and shield rows, as ``--table`` reads."""
    config = results["config"]
    calibration = config["diagnosis"]["shield_calibration"]
    shield = DiagnosisConfig.from_dict(calibration["config"])
    kinds = dict(SHIELD_ROWS)
    rows = [row for row in results["rows"] if row in kinds]  # in the run's order
    if not rows:
        raise ValueError("a demo results file without shield rows")
    records = {name: results["rows"][name] for name in ["baseline", *rows]}
    horizon = horizon_ticks(RolloutConfig.from_dict(config["rollout"]).control_hz)
    return {
        "run": None,
        "pipeline_seed": config["seed"],
        "seed_base": ROUTE_SEED_BASE,
        "routes": results["routes"],
        "seeds": results["seeds"],
        "safe_action": shield.shield_action,
        "oracle": dict(shield.oracle()),
        "thresholds": {row: calibration[kinds[row]]["used"] for row in rows},
        "command": config["command"],
        **summarize(records, rows, horizon),
        "records": records,
    }


def as_probes(labelled: Sequence[tuple[str, dict[str, Any]]]) -> list[tuple[str, Any]]:
    """``--table`` items, a demo's own results file (``vlaad-closedloop-results``) read as the
    probe of its own routes (`own_routes`)."""
    return [
        (label, own_routes(f) if f.get("format") == RESULTS_FORMAT else f) for label, f in labelled
    ]


def summarize(
    records: dict[str, list[dict[str, Any]]], rows: Sequence[str], horizon: int
) -> dict[str, Any]:
    """Each row's figures, each shield row's interventions and its test against the baseline."""
    return {
        "rows": {name: aggregate(recs) for name, recs in records.items()},
        "interventions": {
            row: intervention_summary(records[row], records["baseline"], horizon) for row in rows
        },
        "wilcoxon": compare_rows(records, pairs=[(row, "baseline") for row in rows]),
    }


def pool(found: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Probes of one stack at different pipeline seeds, on the same fresh routes and seeds, as
    one: (pipeline seed, route) pairs (`seeds.pooled_rows`); the thresholds are left out (None)
    unless every probe drove the same ones (a ``--sweep``)."""
    first = found[0]
    records, shields = pooled_records(found)
    horizon = first["interventions"][shields[0]]["horizon_ticks"]
    same = all(f["thresholds"] == first["thresholds"] for f in found)  # e.g. one --sweep
    return {
        "safe_action": first["safe_action"],
        "oracle": first.get("oracle", {}),
        "thresholds": dict(first["thresholds"]) if same else dict.fromkeys(shields),
        **summarize(records, shields, horizon),
    }


def pooled_records(found: Sequence[dict[str, Any]]) -> tuple[dict[str, Any], list[str]]:
    """The episode records of probes at different pipeline seeds on the same fresh routes and
    seeds, each route renamed per seed (`seeds.pooled_rows`), and their shield rows."""
    first = found[0]
    shields = list(first["thresholds"])
    pipeline_seeds = [f.get("pipeline_seed") for f in found]
    if None in pipeline_seeds or len(set(pipeline_seeds)) != len(found):
        raise ValueError(f"expected one probe per pipeline seed, got seeds {pipeline_seeds}")
    for f in found[1:]:
        for key in ("seed_base", "seeds", "routes", "safe_action", "oracle"):
            if f.get(key, {}) != first.get(key, {}):  # files before --oracle: no key, the default
                raise ValueError(f"probe of seed {f['pipeline_seed']}: {key} differs")
        if list(f["thresholds"]) != shields:
            raise ValueError(f"probe of seed {f['pipeline_seed']}: other shield rows")
    runs = [{"config": {"seed": f["pipeline_seed"]}, "rows": f["records"]} for f in found]
    return pooled_rows(runs, ["baseline", *shields]), shields


def gated(found: dict[str, Any], on: Sequence[str], by: str = "road") -> dict[str, Any]:
    """A probe with each shield row ``ROW`` switched on only on the roads ``on`` (`scenario_gate`:
    row ``ROW[a+b]``, composed from its own and the baseline's episodes), figures recomputed."""
    base = found["records"]["baseline"]
    names = {row: gate_label(row, on) for row in found["thresholds"]}
    records = {
        "baseline": base,
        **{names[row]: gate(found["records"][row], base, on, by) for row in names},
    }
    horizon = next(iter(found["interventions"].values()))["horizon_ticks"]
    return {
        **found,
        "thresholds": {names[row]: t for row, t in found["thresholds"].items()},
        "records": records,
        **summarize(records, list(names.values()), horizon),
    }


def gate_choices(
    labelled: Sequence[tuple[str, dict[str, Any]]], budget: float, by: str = "road"
) -> str:
    """Per label (its probes pooled, `pooled_records`) and shield row, where a shield gated by
    road (``by``) would be on at ``budget`` (`scenario_gate.choose_gate`), chosen on them."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for label, found in labelled:
        groups.setdefault(label, []).append(found)
    lines = [
        f"| probes | shield row | on (overrides <= {100 * budget:g} %) | overrides "
        "| Col/km: baseline → gated | next best |",
        "|---|---|---|---:|---:|---|",
    ]
    for label, group in groups.items():
        records, shields = pooled_records(group)
        base = aggregate(records["baseline"])["col_per_km"]
        for row in shields:
            chosen = choose_gate(records[row], records["baseline"], budget, by)
            fits = sorted(
                (c for c in chosen["candidates"] if c["overridden"] <= budget),
                key=lambda c: (c["col_per_km"], c["overridden"]),
            )
            runner = fits[1] if len(fits) > 1 else None
            lines.append(
                f"| {label} | {row} | {_on(chosen)} | {100 * chosen['overridden']:.1f} % "
                f"| {base:.2f} → {chosen['col_per_km']:.2f} "
                f"({100 * (chosen['col_per_km'] / base - 1):+.0f} %) "
                f"| {_on(runner) if runner else '–'}"
                + (
                    f": {100 * runner['overridden']:.1f} %, {runner['col_per_km']:.2f}"
                    if runner
                    else ""
                )
                + " |"
            )
    return "\n".join(lines)


def _on(candidate: dict[str, Any]) -> str:
    return ", ".join(candidate["on"]) or "nowhere (the baseline)"


def pooled_labelled(labelled: Sequence[tuple[str, dict[str, Any]]]) -> list[tuple[str, Any]]:
    """``labelled`` with the probes that share a label pooled (`pool`), in first-seen order."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for label, found in labelled:
        groups.setdefault(label, []).append(found)
    return [(label, pool(group)) for label, group in groups.items()]


def table(labelled: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """One line per shield row of each written probe (``--out`` files)."""
    lines = [
        "| stack | shield (safe action) | threshold | overrides (paired) | Col/km: baseline → "
        "shield | ΔDS [95 % CI] | p |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for label, found in labelled:
        rows, base = found["rows"], found["rows"]["baseline"]["col_per_km"]
        for t in found["wilcoxon"]:
            row, iv = t["a"], found["interventions"][t["a"]]
            col = rows[row]["col_per_km"]
            lo, hi = t["ci95"]
            lines.append(
                f"| {label} | {_source(row, found)} ({found['safe_action']}) "
                f"| {_threshold(found['thresholds'][row])} | {100 * iv['intervention_rate']:.1f} % "
                f"({100 * iv['paired_intervention_rate']:.1f} %) | {base:.2f} → {col:.2f} "
                f"({100 * (col / base - 1):+.0f} %) | {t['mean_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}] "
                f"| {format_p(t['p'])} |"
            )
    return "\n".join(lines)


def pooled_table(labelled: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """`table` of the probes with those that share a label pooled (`pooled_labelled`)."""
    return table(pooled_labelled(labelled))


def scenario_tables(labelled: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """Per label, `tables.scenario_table` of its probes' episodes together (same rows each); a
    ``--policy`` probe's rows are named after the policy that drove."""
    groups: dict[str, list[dict[str, Any]]] = {}
    policies: dict[str, set[str]] = {}
    for label, found in labelled:
        groups.setdefault(label, []).append({"rows": found["records"]})
        policies.setdefault(label, set()).add(found.get("policy", "pretrained"))
    out = []
    for label, docs in groups.items():
        if len(policies[label]) > 1:
            raise ValueError(f"{label}: probes of different policies {sorted(policies[label])}")
        text = scenario_table(*docs)
        (policy,) = policies[label]
        if policy != "pretrained":  # "| pretrained (baseline) |", "| pretrained + shield ..."
            text = text.replace("\n| pretrained ", f"\n| {ROW_LABELS[policy]} ")
        out.append(f"{label}:\n\n{text}")
    return "\n\n".join(out)


def _source(row: str, found: dict[str, Any]) -> str:
    """The shield's risk source as the table names it: token, oracle, or the oracle's model."""
    if "oracle" not in row:
        return "token"
    model = found.get("oracle", {}).get("model", "constant_velocity")
    return "oracle" if model == "constant_velocity" else f"oracle, {model}"


def _threshold(value: float | None) -> str:
    return "per seed" if value is None else f"{value:.3f}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_probe_arguments(parser)
    parser.add_argument("--seed-base", type=int, help="the fresh routes' first seed")
    parser.add_argument("--rows", default="baseline_oracle_shield,baseline_shield")
    parser.add_argument(
        "--pool", action="store_true", help="with --table: pool the files that share a label"
    )
    parser.add_argument(
        "--scenarios",
        action="store_true",
        help="with --table: per-scenario tables, one per label (its files' episodes together)",
    )
    parser.add_argument(
        "--sweep",
        default="",
        metavar="T1,T2,...",
        help="drive each shield row at these thresholds instead of its calibrated one (rows "
        "ROW@T): the trade of overrides against collisions, never a choice of threshold",
    )
    parser.add_argument(
        "--oracle",
        default="",
        metavar="KEY:VALUE[,KEY:VALUE]",
        help="the oracle shield's OracleConfig fields (e.g. model:lookahead,period_ticks:5); "
        "default: the oracle the run calibrated (vlaad demo --shield-oracle)",
    )
    parser.add_argument(
        "--hold",
        type=int,
        default=None,
        metavar="TICKS",
        help="the shields' minimum hold in control ticks (default: the run's); with --sweep",
    )
    parser.add_argument(
        "--action",
        choices=sorted(SAFE_ACTIONS),
        default=None,
        help="the shields' safe action (default: the run's); with --sweep",
    )
    parser.add_argument(
        "--policy",
        choices=AGENT_POLICIES,
        default="pretrained",
        help="the run's policy that drives, alone (the baseline row) and behind each shield "
        "(default: pretrained); another one with --sweep",
    )
    parser.add_argument(
        "--gate",
        default="",
        metavar="ROAD[+ROAD]",
        help="with --table: each shield row switched on only on these road types (rows "
        "ROW[a+b], composed from the probe's own episodes: the baseline's elsewhere)",
    )
    parser.add_argument(
        "--gate-by",
        choices=sorted(GATE_KEYS),
        default="road",
        help="what --gate and --choose-gate name: the road type (default; a map knows it) or the "
        "scenario (privileged: it tells a blocked motorway from a free one)",
    )
    parser.add_argument(
        "--choose-gate",
        type=float,
        default=None,
        metavar="BUDGET",
        help="with --table: the scenarios to gate each shield row on, chosen on these files "
        "(pooled per label): the fewest collisions per km at overrides <= BUDGET (e.g. 0.1)",
    )
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if args.table:
        if args.choose_gate is not None:
            budget = args.choose_gate
            return print_labelled_table(
                parser, args.table, lambda lab: gate_choices(as_probes(lab), budget, args.gate_by)
            )
        printer = scenario_tables if args.scenarios else pooled_table if args.pool else table
        on = [s for s in args.gate.split("+") if s]
        return print_labelled_table(
            parser,
            args.table,
            lambda lab: printer(
                [(k, gated(f, on, args.gate_by) if on else f) for k, f in as_probes(lab)]
            ),
        )
    if args.run is None or args.seed_base is None:
        parser.error("a run directory and --seed-base are needed (or --table)")
    rows = [r for r in args.rows.split(",") if r]
    try:
        sweep = [float(t) for t in args.sweep.split(",") if t]
        oracle = oracle_pairs(args.oracle) if args.oracle else None
        found = probe(
            args.run,
            args.seed_base,
            rows,
            args.workers,
            sweep=sweep,
            oracle=oracle,
            hold_ticks=args.hold,
            action=args.action,
            policy=args.policy,
        )
    except ValueError as err:
        parser.error(str(err))
    print(f"{len(found['routes'])} fresh routes from seed {args.seed_base} x {found['seeds']}")
    print(table([(args.run.name, found)]))
    write_probe(args.out, "vlaad-fresh-routes", "benchmarks/probe_fresh_routes.py", argv, found)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
