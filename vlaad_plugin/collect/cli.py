"""`vlaad collect --preset {smoke,quick,full} --out DIR [--resume] [--workers N]`."""

from __future__ import annotations

import argparse
import json
import sys

from vlaad_plugin.collect.config import PRESETS, CollectConfig, preset
from vlaad_plugin.collect.runner import collect
from vlaad_plugin.executors import add_executor_arguments, executor_from_args
from vlaad_plugin.sim.cameras import CAMERAS

__all__ = ["add_arguments", "config_from_args", "parse_set", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="smoke",
        help="collection size (default: smoke)",
    )
    parser.add_argument(
        "--out", required=True, help="output folder (manifest.jsonl, clips/, DATASET.md)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue an interrupted collection in --out"
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--seed", type=int, default=None, help="base seed (default: the preset's)")
    parser.add_argument(
        "--frame-size", type=int, default=None, help="frame side in pixels (default: the preset's)"
    )
    parser.add_argument(
        "--captions",
        choices=["template", "ollama"],
        default=None,
        help="caption source (ollama: local server, falls back to templates)",
    )
    parser.add_argument(
        "--failing-agent",
        default=None,
        help="'degraded', 'expert' or 'module:factory' (factory(seed=...) -> agent(env) -> action)",
    )
    parser.add_argument(
        "--failing-agent-checkpoint",
        default=None,
        metavar="DIR",
        help="a checkpoint handed to the 'module:factory' failing agent as "
        "factory(seed=..., checkpoint=DIR); e.g. --failing-agent "
        "vlaad_plugin.recipes.tfpp.agent:collection_driver --failing-agent-checkpoint "
        "RUN/policies/pretrained with --preset policy (a TF++-style policy drives every "
        "episode, at its 20 Hz clocks)",
    )
    parser.add_argument(
        "--camera",
        choices=list(CAMERAS),
        default=None,
        help="what films the episodes: sim (default: the project's square render), stock "
        "(highway-env's own viewer settings) or mixed (both); ranges: --set "
        "camera_scaling_range=[0.8,1.25] --set camera_centering_jitter=0.05",
    )
    parser.add_argument(
        "--record-oracle",
        nargs="?",
        const="",
        default=None,
        metavar="SPEC",
        help="record the privileged oracle risk of every clip frame (meta['oracle_risk']): the "
        "target of --backbone-objective oracle and the streaming metrics' oracle row; SPEC "
        "picks the oracle (default: constant velocity), e.g. model:brake,horizon_s:6",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=JSON",
        help="override any CollectConfig field, e.g. --set failure_episodes=5",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(parser)  # --executor process|ray, --ray-address, --max-retries


def parse_set(items: list[str]) -> dict:
    """``--set KEY=JSON`` items as a dict of config changes (a value that is not JSON: a string)."""
    changes = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set: expected KEY=JSON, got {item!r}")
        try:
            changes[key] = json.loads(raw)
        except json.JSONDecodeError:
            changes[key] = raw  # a bare string
    return changes


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    """The `CollectConfig` that parsed `vlaad collect` flags ask for: the preset, then
    ``--seed`` / ``--frame-size`` / ... / ``--camera`` / ``--record-oracle [SPEC]``, then each
    ``--set``."""
    config = preset(args.preset)
    changes = {}
    names = ("seed", "frame_size", "captions", "failing_agent", "failing_agent_checkpoint",
             "camera")  # fmt: skip
    for name in names:
        value = getattr(args, name)
        if value is not None:
            changes[name] = value
    if args.record_oracle is not None:  # --record-oracle [SPEC]
        changes.update(record_oracle=True, oracle=args.record_oracle)
    changes.update(parse_set(args.set))
    if changes:
        config = type(config).from_dict({**config.to_dict(), **changes})
    return config


def run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
    except (ValueError, TypeError) as err:  # a bad preset field, --set or --record-oracle SPEC
        print(f"vlaad collect: error: {err}", file=sys.stderr)
        return 2
    executor = executor_from_args(args)  # None: the local process pool of --workers
    try:
        summary = collect(
            config,
            args.out,
            resume=args.resume,
            workers=args.workers,
            executor=executor,
            progress=not args.no_progress,
        )
    finally:
        if executor is not None:
            executor.shutdown()
    print(
        f"collected {summary.clips_written} new clips ({summary.clips_total} in total) from "
        f"{summary.shards_run}/{summary.shards_total} shards in {summary.wall_s:.1f} s "
        f"({summary.frames_simulated / max(summary.wall_s, 1e-9):.1f} frames/s); "
        f"manifest {summary.out_dir}/manifest.jsonl, card {summary.out_dir}/DATASET.md"
    )
    return 0
