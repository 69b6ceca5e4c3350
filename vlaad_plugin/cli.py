"""The `vlaad` command line: one subcommand per concern, each imported only when it runs."""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["main", "COMMANDS"]

# name -> (module, one-line help). Each module defines `add_arguments(parser)` and `run(args) -> int`
# (modules that serve several subcommands define `add_<name>_arguments` / `run_<name>` instead).
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("vlaad_plugin.collect.cli", "collect the highway-Collide clip dataset"),
    "collect-stock": (
        "vlaad_plugin.collect.stock_envs",
        "collect clips from highway-env's own envs (gym.make ids), filmed by their own viewer",
    ),
    "train": ("vlaad_plugin.training.cli", "train a VLAAD / VLAAD-MIL scorer on a manifest"),
    "evaluate": ("vlaad_plugin.training.cli", "evaluate a trained scorer on a manifest"),
    "train-ddp": (
        "vlaad_plugin.distributed.ddp",
        "train scorer heads data-parallel (torchrun; one process without it)",
    ),
    "train-policy-ddp": (
        "vlaad_plugin.distributed.ddp_policy",
        "behaviour-clone the TF++-style policy data-parallel (torchrun; one process without it)",
    ),
    "export": ("vlaad_plugin.export.cli", "export a scorer to ONNX"),
    "demo": ("vlaad_plugin.pipeline.cli", "the main job: the closed-loop comparison end to end"),
    "levers": (
        "vlaad_plugin.pipeline.levers",
        "fine-tune and evaluate recipe levers (risk lr, logit or history input, frames, sets, epochs) on a run",
    ),
    "report": (
        "vlaad_plugin.closedloop.published",
        "publish a run's results.json under docs/results and print the README's tables",
    ),
}


def _hooks(name: str):
    module = importlib.import_module(COMMANDS[name][0])
    add = getattr(module, f"add_{name}_arguments", None) or module.add_arguments
    run = getattr(module, f"run_{name}", None) or module.run
    return add, run


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="vlaad", description="vlaad-plugin command line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] not in COMMANDS:
        parser.parse_args(argv)  # prints help / "invalid choice" listing the valid commands
        parser.print_help()
        return 2
    name = argv[0]
    add, run = _hooks(name)
    sub_parser = argparse.ArgumentParser(prog=f"vlaad {name}", description=COMMANDS[name][1])
    add(sub_parser)
    args = sub_parser.parse_args(argv[1:])
    return int(run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
