"""Would the token warn if the crashes came later? Its closed-loop warning after an expert warm-up.

    ./run python benchmarks/probe_warmup_warning.py RUN --warmup-s 0 3 [--scorer DIR] [--workers 2]
        [--compare NAME=DIR ...] [--fresh-seed-base N] [--out F.json]

RUN is a finished `vlaad demo` run directory (TF++ stack). Its pretrained policy drives the
calibration routes (training configurations, as the shield calibration) and the evaluation routes
(seed 0 each), once per warm-up: the privileged expert drives the first ``--warmup-s`` seconds
(`vlaad_plugin.closedloop.rollout.WarmupAgentFactory`), then the policy takes over, while the
run's VLAAD-MIL token (or ``--scorer``'s: a scorer directory or shipped name) and the oracle
watch every tick (`adapters.shield.TraceAgentFactory`); ``--compare NAME=DIR`` traces more
scorers on the same episodes. For each warm-up it prints the per-tick warning
(`closedloop.shield_metrics.warning_summary`, scored from the hand-over on) and the first contacts
after it. Nothing is trained and no threshold is chosen, so the evaluation routes may be used:
this is a diagnosis, not a row. With ``--fresh-seed-base N`` a third route set, ``fresh``, drives
the evaluation configurations with route seeds from N on: routes no run has seen.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin.adapters.shield import TraceAgentFactory
from vlaad_plugin.closedloop.published import write_probe
from vlaad_plugin.closedloop.rollout import RolloutConfig, WarmupAgentFactory, evaluate
from vlaad_plugin.closedloop.routes import Route, make_routes
from vlaad_plugin.closedloop.shield_metrics import first_contact_s, horizon_ticks, warning_summary
from vlaad_plugin.pipeline.diagnosis import calibration_routes
from vlaad_plugin.pipeline.presets import PRESETS
from vlaad_plugin.recipes import tfpp
from vlaad_plugin.sim.oracle import oracle_pairs


def first_contacts(records: Sequence[dict], after: int, control_hz: float) -> dict[str, Any]:
    """Episodes with a contact after the hand-over, and the quartiles of its time after it."""
    times = first_contact_s(records, control_hz, after_tick=after)
    late = [t for t in times if t > 0]
    q = [float(v) for v in np.quantile(late, [0.25, 0.5, 0.75])] if late else None
    return {
        "episodes": len(records),
        "during_warmup": len(times) - len(late),
        "after": len(late),
        "quartiles_s": q,
    }


def probe(
    run: Path,
    warmups: Sequence[float],
    workers: int,
    progress: bool = True,
    scorer: str | None = None,
    fresh_seed_base: int | None = None,
    compare: Sequence[tuple[str, str]] = (),
    oracles: Sequence[tuple[str, tuple[tuple[str, Any], ...]]] = (),
) -> dict[str, Any]:
    results = json.loads((run / "results.json").read_text())
    if results.get("policy") != "tfpp":
        raise SystemExit(f"{run}: a TF++ run is expected, got policy {results.get('policy')!r}")
    rollout = RolloutConfig.from_dict(results["config"]["rollout"])
    stored = results["config"]["preset"]  # the run's preset, CLI overrides included
    preset = PRESETS[stored["name"]].replace(
        n_routes=stored["n_routes"], route_seconds=stored["route_seconds"]
    )
    route_sets = {
        "calibration": calibration_routes(results["config"]["train_configs"], preset),
        "evaluation": [Route.from_dict(r) for r in results["routes"]],
    }
    if fresh_seed_base is not None:
        route_sets["fresh"] = make_routes(
            results["config"]["held_out_configs"],
            preset.n_routes,
            duration_s=preset.route_seconds,
            seed_base=fresh_seed_base,
        )
    base = tfpp.RECIPE.agent_factory(str((run / "policies" / "pretrained").resolve()), None)
    if scorer is None:
        scorer = str((run / "scorers" / "vlaad_mil").resolve())
    horizon = horizon_ticks(rollout.control_hz)
    out: dict[str, Any] = {
        "command": results["config"]["command"],
        "versions": results["versions"],
        "seeds": [0],
        "scorer": scorer,
        "fresh_seed_base": fresh_seed_base,
        "compare": dict(compare),
        "oracles": {name: dict(pairs) for name, pairs in oracles},
        "warmups": {},
    }
    for seconds in warmups:
        ticks = int(round(seconds * rollout.control_hz))
        factory = TraceAgentFactory(
            WarmupAgentFactory(base, ticks),
            scorer,
            True,
            rollout.frame_stride,
            tuple(compare),
            tuple(oracles),
        )
        traced = ("token", "oracle", *(name for name, _ in compare), *(n for n, _ in oracles))
        entry: dict[str, Any] = {"ticks": ticks}
        for name, routes in route_sets.items():
            t0 = time.perf_counter()
            records = evaluate(
                {"w": factory}, routes, out["seeds"], rollout, workers=workers, progress=progress
            )["w"]
            entry[name] = {
                "seconds": round(time.perf_counter() - t0, 1),
                "contacts": first_contacts(records, ticks, rollout.control_hz),
                **{src: warning_summary(records, src, horizon, from_tick=ticks) for src in traced},
            }
        out["warmups"][f"{seconds:g}"] = entry
    return out


def _fmt(w: dict[str, Any]) -> str:
    return "n/a" if w["auc"] is None else f"{w['auc']:.3f} ({w['positives']} / {w['ticks']})"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="a finished vlaad demo run directory (TF++)")
    parser.add_argument("--warmup-s", type=float, nargs="+", default=[0.0, 3.0])
    parser.add_argument(
        "--scorer",
        default=None,
        help="the token's scorer: a directory or shipped name (default: RUN/scorers/vlaad_mil)",
    )
    parser.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="also trace this scorer (a directory or shipped name) as NAME",
    )
    parser.add_argument(
        "--compare-oracle",
        action="append",
        default=[],
        metavar="NAME=KEY:VALUE[,KEY:VALUE]",
        help="also trace an oracle with these OracleConfig fields as NAME "
        "(e.g. lookahead=model:lookahead)",
    )
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--fresh-seed-base",
        type=int,
        default=None,
        help="also drive the evaluation configurations on routes seeded from this value on",
    )
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if any(s < 0 for s in args.warmup_s):
        parser.error("--warmup-s: seconds must be >= 0")
    compare = [tuple(item.split("=", 1)) for item in args.compare]
    if any(len(c) != 2 or not all(c) for c in compare):
        parser.error("--compare: expected NAME=DIR")
    try:
        oracles = []
        for item in args.compare_oracle:
            name, sep, spec = item.partition("=")
            if not (sep and name):
                raise ValueError(f"expected NAME=KEY:VALUE[,KEY:VALUE], got {item!r}")
            oracles.append((name, oracle_pairs(spec)))
    except ValueError as err:
        parser.error(f"--compare-oracle: {err}")
    found = probe(
        args.run,
        args.warmup_s,
        args.workers,
        scorer=args.scorer,
        fresh_seed_base=args.fresh_seed_base,
        compare=compare,
        oracles=oracles,
    )
    others = [name for name, _ in compare] + [name for name, _ in oracles]
    print("| warm-up | routes | token AUC (+ / ticks) | oracle AUC | "
          + "".join(f"{n} AUC | " for n in others)
          + "contacts after hand-over (quartiles, s) | contacts during warm-up |")  # fmt: skip
    print("|---:|---|---:|---:|" + "---:|" * len(others) + "---:|---:|")
    for seconds, entry in found["warmups"].items():
        for name in [k for k in entry if k != "ticks"]:
            e = entry[name]
            c = e["contacts"]
            q = (
                "n/a"
                if c["quartiles_s"] is None
                else " / ".join(f"{v:.1f}" for v in c["quartiles_s"])
            )
            cells = [_fmt(e[src]) for src in ("token", "oracle", *others)]
            print(
                f"| {seconds} s | {name} | {' | '.join(cells)} | "
                f"{c['after']} of {c['episodes']} ({q}) | {c['during_warmup']} |"
            )
    write_probe(args.out, "vlaad-warmup-warning", "benchmarks/probe_warmup_warning.py", argv, found)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
