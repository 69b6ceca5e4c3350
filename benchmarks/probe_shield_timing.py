"""Does the shield's timing matter? Its own engagements replayed at random times (a placebo).

    ./run python benchmarks/probe_shield_timing.py RUN [--row baseline_oracle_shield]
        [--keep-times] [--workers 1] [--out F.json]
    ./run python benchmarks/probe_shield_timing.py --table LABEL=F.json [LABEL=F.json ...]

RUN is a finished `vlaad demo` run directory (any stack) with the shield row ROW. Each of ROW's
evaluation episodes keeps its engagements (as many, as long) but at random times within its
length (`vlaad_plugin.placebo.shuffled_schedule`, seeded by the episode's reset seed), replayed by
a shield that follows them tick for tick (`PlaceboToken` behind `ShieldConfig(threshold=0.5,
min_hold_ticks=1)`) with ROW's safe action, in front of the run's pretrained policy on the same
routes and seeds. Printed: the method rows of the baseline, ROW and the placebo, their
intervention rates, and route-paired one-sided Wilcoxon tests: ROW > placebo (what the risk's
timing adds), placebo > baseline (what the overrides add wherever they fall). ``--keep-times``
replays ROW's own times instead, which must reproduce ROW episode for episode: a check of the
replay. Nothing is trained or tuned, so the evaluation routes are used: this is a control for a
measured row, not a row.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin import recipes
from vlaad_plugin.adapters.shield import SAFE_ACTIONS, ShieldedAgent
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.published import add_probe_arguments, print_labelled_table, write_probe
from vlaad_plugin.closedloop.rollout import RolloutConfig, evaluate
from vlaad_plugin.closedloop.routes import Route
from vlaad_plugin.closedloop.shield_metrics import (
    horizon_ticks,
    intervention_summary,
    shield_episode,
)
from vlaad_plugin.closedloop.stats import compare_rows
from vlaad_plugin.closedloop.tables import format_p
from vlaad_plugin.pipeline.report import git_head
from vlaad_plugin.placebo import PlaceboToken, shuffled_schedule
from vlaad_plugin.shield import ShieldConfig

FOLLOW = ShieldConfig(threshold=0.5, min_hold_ticks=1)
"""A shield that is engaged exactly on the ticks whose replayed risk is 1."""


@dataclass(frozen=True)
class ScheduledShieldFactory:
    """The pretrained agent behind a shield that follows a fixed schedule per episode."""

    agent: Any
    schedules: tuple[tuple[int, tuple[float, ...]], ...]  # (episode reset seed, 0/1 per tick)
    action: str

    @property
    def policy_dir(self) -> str | None:
        return getattr(self.agent, "policy_dir", None)

    def build(self) -> ShieldedAgent:
        token = PlaceboToken({seed: np.asarray(s) for seed, s in self.schedules})
        return ShieldedAgent(
            self.agent.build(), token, FOLLOW, safe_action=SAFE_ACTIONS[self.action]
        )


def schedules(records: Sequence[dict[str, Any]], keep_times: bool) -> dict[int, np.ndarray]:
    """``{episode reset seed: 0/1 per tick}`` of a shield row's episodes, shuffled or kept."""
    out = {}
    for rec in records:
        log = shield_episode(rec)
        if log is None:
            raise SystemExit(f"{rec['route']}#{rec['seed']}: not a shield row's record")
        n, seed = int(log["ticks"]), int(rec["episode_seed"])
        if keep_times:
            s = np.zeros(n + 1, np.float32)
            for start, end in log["intervals"]:
                s[start:end] = 1.0
        else:
            s = shuffled_schedule(log["intervals"], n, seed)
        out[seed] = s
    return out


def probe(
    run: Path, row: str, keep_times: bool, workers: int, progress: bool = True
) -> dict[str, Any]:
    results = json.loads((run / "results.json").read_text())
    recipe = recipes.get(results["policy"])
    shielded = json.loads((run / "eval" / "diagnosis_records.json").read_text())
    if row not in shielded:
        raise SystemExit(f"{run}: no {row!r} row (it has {sorted(shielded)})")
    baseline = json.loads((run / "eval" / "records.json").read_text())["baseline"]
    rollout = RolloutConfig.from_dict(results["config"]["rollout"])
    action = results["config"]["preset"]["shield_action"]
    pretrained = run / f"policies{recipe.dir_suffix}" / "pretrained"
    base = recipe.agent_factory(str(pretrained.resolve()), None)
    found = schedules(shielded[row], keep_times)
    factory = ScheduledShieldFactory(
        base, tuple((k, tuple(float(x) for x in v)) for k, v in found.items()), action
    )
    routes = [Route.from_dict(r) for r in results["routes"]]
    placebo = evaluate(
        {"placebo": factory}, routes, results["seeds"], rollout, workers=workers, progress=progress
    )["placebo"]
    rows = {"baseline": baseline, row: shielded[row], "placebo": placebo}
    horizon = horizon_ticks(rollout.control_hz)
    same = sum(
        a["driving_score"] == b["driving_score"] and a["infractions"] == b["infractions"]
        for a, b in zip(shielded[row], placebo, strict=True)
    )
    return {
        "run": str(run),
        "row": row,
        "safe_action": action,
        "keep_times": keep_times,
        "command": results["config"]["command"],
        "versions": results["versions"],
        "git_head": git_head(),
        "episodes_equal_to_row": int(same),
        "rows": {name: aggregate(recs) for name, recs in rows.items()},
        "interventions": {
            name: intervention_summary(rows[name], baseline, horizon) for name in (row, "placebo")
        },
        "wilcoxon": compare_rows(
            rows, pairs=((row, "placebo"), ("placebo", "baseline"), (row, "baseline"))
        ),
        "placebo_records": [{k: v for k, v in r.items() if k != "risk"} for r in placebo],
    }


def _pct(a: float, base: float) -> str:
    return f"{100 * (a / base - 1):+.0f} %"


def _test(found: dict[str, Any], a: str, b: str) -> dict[str, Any]:
    return next(t for t in found["wilcoxon"] if (t["a"], t["b"]) == (a, b))


def table(labelled: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """One line per probe: the shield row, its timing placebo, and row > placebo."""
    lines = [
        "| stack | risk | safe action | overrides (paired) | Col/km | ΔDS (p) "
        "| placebo: overrides (paired) | Col/km | ΔDS (p) | row > placebo: ΔDS [95 % CI], p |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, found in labelled:
        row, rows, iv = found["row"], found["rows"], found["interventions"]
        base = rows["baseline"]["col_per_km"]
        cells = [label, "oracle" if "oracle" in row else "token", found["safe_action"]]
        for name in (row, "placebo"):
            t = _test(found, name, "baseline")
            cells += [
                f"{100 * iv[name]['intervention_rate']:.1f} % "
                f"({100 * iv[name]['paired_intervention_rate']:.1f} %)",
                f"{rows[name]['col_per_km']:.2f} ({_pct(rows[name]['col_per_km'], base)})",
                f"{t['mean_diff']:+.2f} ({format_p(t['p'])})",
            ]
        t = _test(found, row, "placebo")
        lo, hi = t["ci95"]
        cells.append(f"{t['mean_diff']:+.2f} [{lo:+.2f}, {hi:+.2f}], {format_p(t['p'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_probe_arguments(parser)
    parser.add_argument("--row", default="baseline_oracle_shield", help="the shield row")
    parser.add_argument(
        "--keep-times", action="store_true", help="replay the row's own times (a check)"
    )
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if args.table:
        return print_labelled_table(parser, args.table, table)
    if args.run is None:
        parser.error("a run directory is needed (or --table)")
    found = probe(args.run, args.row, args.keep_times, args.workers)
    print(
        f"{args.row} ({found['safe_action']}), {'own' if args.keep_times else 'shuffled'} "
        f"times: {found['episodes_equal_to_row']} of {len(found['placebo_records'])} "
        "episodes equal to the row's"
    )
    print(table([(args.run.name, found)]))
    write_probe(args.out, "vlaad-shield-timing", "benchmarks/probe_shield_timing.py", argv, found)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
