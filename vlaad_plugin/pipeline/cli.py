"""``vlaad demo``: the command line of the pipeline (see `vlaad_plugin.pipeline`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vlaad_plugin import recipes
from vlaad_plugin.adapters.shield import SAFE_ACTIONS
from vlaad_plugin.closedloop.shield_metrics import THRESHOLD_RULES
from vlaad_plugin.executors import add_executor_arguments, executor_from_args
from vlaad_plugin.pipeline.presets import PRESETS
from vlaad_plugin.pipeline.run import run_pipeline
from vlaad_plugin.pipeline.stages import STAGES, scorer_sources
from vlaad_plugin.pipeline.token_demo import run_token
from vlaad_plugin.recipes.diagnosis import parse_rows
from vlaad_plugin.sim.oracle import MODELS as ORACLE_MODELS

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``vlaad demo``."""
    parser.add_argument(
        "--preset",
        default="quick",
        choices=[*PRESETS, "token"],
        help="pipeline size (default quick, ~20 min on 2 cores); token: the short RiskToken demo",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run directory (default runs/demo-<preset>)"
    )
    parser.add_argument(
        "--policy",
        default=recipes.DEFAULT_RECIPE,
        choices=list(recipes.names()),
        help="the driving policy the token is plugged into (default tfpp)",
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: preset's)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of the main process (default 1)",
    )
    parser.add_argument(
        "--manifest",
        type=Path,
        default=None,
        help="use this clip manifest instead of collecting one",
    )
    parser.add_argument(
        "--redo", choices=STAGES, default=None, help="re-run this stage and every later one"
    )
    parser.add_argument(
        "--rows",
        default=None,
        help="diagnosis rows to add: 'all', 'none' or a comma list of finetune_oracle, "
        "finetune_placebo, baseline_shield, baseline_oracle_shield (default: the preset's, none)",
    )
    parser.add_argument(
        "--shield-rule",
        default=None,
        choices=THRESHOLD_RULES,
        help="how the shield rows pick their threshold on the training configurations: budget "
        "(the lowest whose replayed shield overrides at most --shield-budget of the ticks; the "
        "default), youden, or driven (from budget's threshold up a ladder until the shield driven "
        "on the calibration routes overrides at most --shield-budget)",
    )
    parser.add_argument(
        "--shield-budget",
        type=float,
        default=None,
        help="the budget / driven rules' intervention budget, a fraction of ticks (default 0.10)",
    )
    parser.add_argument(
        "--shield-action",
        default=None,
        choices=tuple(SAFE_ACTIONS),
        help="what the shield rows do while engaged: brake (full braking, the agent's steering "
        "kept; the default), recover (full braking, steering back onto the route), follow "
        "(adaptive cruise on a forward sensor: hold the speed, brake for what is ahead, steer "
        "along the route) or expert (the privileged expert drives the engaged ticks: a fallback "
        "controller)",
    )
    parser.add_argument(
        "--shield-hold",
        type=float,
        default=None,
        metavar="SECONDS",
        help="the shield rows' minimum hold once engaged (default 0.5 s; at least one tick)",
    )
    parser.add_argument(
        "--shield-oracle",
        default=None,
        choices=ORACLE_MODELS,
        help="the oracle shield row's oracle, in its calibration and its row: constant_velocity "
        "(the default) or lookahead (highway-env's physics and drivers run 3 s ahead on a copy "
        "of the road, the ego holding its controls) or takeover (whether the privileged expert "
        "taking over at the next check would still avoid that contact; use with --shield-action "
        "expert) or brake (a filter of the agent's proposed action on every tick: would full "
        "braking from the next tick still avoid every contact at constant velocities; use with "
        "--shield-hold 0.05)",
    )
    parser.add_argument(
        "--scorers",
        default="train",
        metavar="{" + ",".join(scorer_sources()) + "} or DIR",
        help="train: the preset trains its own VLAAD / VLAAD-MIL scorers (default); shipped: "
        "use the VLAAD-MIL / VLAAD heads of the default shipped scorer (highway-embedded); a "
        "shipped scorer's name: that one's heads; a `vlaad train` run directory: its seed-0 "
        "full and no_mil heads (e.g. trained on the crashes of the policy it guards)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--seconds", type=float, default=8.0, help="token preset: seconds to drive")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pipeline / token preset")
    add_executor_arguments(parser)  # --executor process|ray, --ray-address, --max-retries


def run(args: argparse.Namespace) -> int:
    """Run ``vlaad demo``; returns the exit status."""
    if args.preset == "token":
        return run_token(args)
    suffix = recipes.get(args.policy).dir_suffix
    out = args.out or Path("runs") / f"demo-{args.preset}{suffix}"
    executor = None
    if getattr(args, "executor", "process") != "process" or getattr(args, "ray_address", None):
        executor = executor_from_args(args, workers=args.workers)
    preset = PRESETS[args.preset]
    try:
        if args.rows is not None:
            preset = preset.replace(rows=parse_rows(args.rows))
        if args.shield_rule is not None:
            preset = preset.replace(shield_rule=args.shield_rule)
        if args.shield_budget is not None:
            preset = preset.replace(shield_budget=args.shield_budget)
        if args.shield_action is not None:
            preset = preset.replace(shield_action=args.shield_action)
        if args.shield_hold is not None:
            preset = preset.replace(shield_hold_s=args.shield_hold)
        if args.shield_oracle is not None:
            preset = preset.replace(shield_oracle=args.shield_oracle)
        run_pipeline(
            preset,
            out,
            workers=args.workers,
            threads=args.threads,
            manifest=args.manifest,
            redo=args.redo,
            progress=not args.quiet,
            seed=args.seed,
            executor=executor,
            policy=args.policy,
            scorers=args.scorers,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad demo: error: {err}", file=sys.stderr)
        return 2
    print((Path(out) / "results.md").read_text())
    print(f"run directory: {Path(out).resolve()}")
    return 0
