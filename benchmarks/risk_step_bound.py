"""How far the fine-tune *could* move the zero-initialised risk weights, and how far they moved.

    ./run python benchmarks/risk_step_bound.py docs/results/tfpp-quick-levers*.json

AdamW moves a weight by about its learning rate per step when the gradient keeps its sign (the
update is ``lr * m / sqrt(v)``, and ``|m| <= sqrt(v)``), so a risk weight that starts at zero is
at most about ``risk lr x steps`` from it after the fine-tune. For every risk cell of the
`vlaad levers` files given this takes that budget and the largest move the cell's file records
(`recipes.tfpp.training.risk_movement`), and prints, per (risk lr, steps), the range of their
ratio and of the spread (how far apart the token puts risk 0 and 1). A ratio near 1 says the risk weights ran at the optimiser's speed limit
for the whole fine-tune: the recipe's step budget, not the gradient, bounded what the token
could do.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def risk_cells(results: dict) -> list[dict]:
    """Every risk cell of a lever results file: its risk lr, steps, budget and movement."""
    out = []
    for cell, meta in results["cells"].items():
        fine = meta.get("finetune", {})
        moved = fine.get("risk_movement")
        if moved is None or "pretrain" in meta:  # no risk input; pretok: its pretraining too
            continue
        config = fine["train_config"]
        lr = config["lr"] * config.get("risk_lr_scale", 1.0)
        budget = lr * fine["steps"]
        out.append(
            {
                "cell": cell,
                "lr": lr,
                "steps": fine["steps"],
                "budget": budget,
                "max_abs": moved["max_abs"],
                "ratio": moved["max_abs"] / budget,
                "spread": moved["spread"],
            }
        )
    return out


def grouped_table(cells: list[dict]) -> str:
    """One row per (risk lr, steps): how many cells, their ratio and spread ranges."""
    groups: dict[tuple[float, int], list[dict]] = {}
    for c in cells:
        groups.setdefault((c["lr"], c["steps"]), []).append(c)
    lines = [
        "| risk lr | steps | lr x steps | cells | max Δw / (lr x steps) | spread | levers |",
        "|---:|---:|---:|---:|---:|---:|---|",
    ]
    for (lr, steps), group in sorted(groups.items()):
        ratio = [c["ratio"] for c in group]
        spread = [c["spread"] for c in group]
        levers = sorted({c["cell"].split("/")[0] for c in group})
        lines.append(
            f"| {lr:g} | {steps} | {lr * steps:.4g} | {len(group)} | "
            f"{min(ratio):.2f} to {max(ratio):.2f} | {min(spread):.3g} to {max(spread):.3g} | "
            f"{', '.join(levers)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", type=Path, help="vlaad levers --publish files")
    args = parser.parse_args(argv)
    cells = []
    for path in args.results:
        try:
            results = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            parser.error(f"{path}: {err}")
        if results.get("format") != "vlaad-lever-results":
            parser.error(f"{path}: not a vlaad levers file (format {results.get('format')!r})")
        cells += risk_cells(results)
    if not cells:
        parser.error("no risk cell in the files given")
    print(grouped_table(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
