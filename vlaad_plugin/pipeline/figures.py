"""The README's diagnosis figures, redrawn from published result files or a finished run.

Not imported by ``vlaad_plugin.pipeline`` so that ``python -m vlaad_plugin.pipeline.figures``
runs it cleanly.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from vlaad_plugin.closedloop.figures import plot_stacks_ci
from vlaad_plugin.pipeline.diagnosis import redraw_shield_episode

__all__ = ["STACK_LABELS", "main"]


STACK_LABELS = {"tfpp": "TF++", "sb3": "SB3 PPO", "lerobot": "LeRobot ACT"}
"""The published stacks the all-stacks figure draws, in its order."""


def main(argv: Sequence[str] | None = None) -> None:
    """The README's diagnosis figures.

    ``python -m vlaad_plugin.pipeline.figures stacks docs/results docs/shield_rows_ci.png``
    draws DS and Col/km per row for every published ``<stack>-quick-diagnosis.json``;
    ``python -m vlaad_plugin.pipeline.figures episode RUN_DIR PNG`` redraws a run's shield
    episode with its frames (`redraw_shield_episode`).
    """
    parser = argparse.ArgumentParser(prog="python -m vlaad_plugin.pipeline.figures")
    sub = parser.add_subparsers(dest="what", required=True)
    stacks = sub.add_parser("stacks", help="DS and Col/km per row, every published stack")
    stacks.add_argument("results", type=Path, help="folder of <stack>-quick-diagnosis.json")
    stacks.add_argument("out", type=Path, help="PNG to write")
    episode = sub.add_parser("episode", help="redraw a run's shield episode with its frames")
    episode.add_argument("run", type=Path, help="a run directory with diagnosis rows")
    episode.add_argument("out", type=Path, help="PNG to write")
    args = parser.parse_args(argv)
    if args.what == "episode":
        print(redraw_shield_episode(args.run, args.out))
        return
    found = {
        label: json.loads(path.read_text())
        for key, label in STACK_LABELS.items()
        if (path := args.results / f"{key}-quick-diagnosis.json").is_file()
    }
    if not found:
        raise ValueError(f"{args.results}: no <stack>-quick-diagnosis.json to draw")
    print(plot_stacks_ci(found, args.out), list(found))


if __name__ == "__main__":
    main()
