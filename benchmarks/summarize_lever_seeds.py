"""Pool `vlaad levers` files of runs that differ only in their pipeline seed into one table.

    ./run python benchmarks/summarize_lever_seeds.py docs/results/A.json docs/results/B.json \
        docs/results/C.json --what "what the runs are" --out docs/results/NAME.json \
        [--orders reseed1,reseed2] [--outcomes]

Each input is a ``vlaad levers --publish`` file; `vlaad_plugin.pipeline.lever_seeds` says what
is pooled and how; with ``--orders`` the paper recipe's rows and those reseed levers' rows are
pooled once more, as draws of one recipe (`lever_seeds.orders`). Writes the sources and the
pooled table (format `lever_seeds.FORMAT`; the README shows the table verbatim for a file under
docs/results/, recomputed there from the sources) and prints the table, then, where the files
have them, the tests between two cells (`lever_results.cross_table`: MIL vs its lever's placebo,
a combined lever vs its lever without the last atom; recorded too); ``--outcomes`` also prints,
per pooled row, how its episodes ended and its infractions by kind.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.pipeline import lever_results, lever_seeds
from vlaad_plugin.pipeline.report import git_head


def outcomes_table(rows: dict[str, list[dict]]) -> str:
    """Per row: episodes, how they ended, route completion, infraction score and infractions
    (``inf: <kind>``: how many of that kind)."""
    ends = sorted({r["outcome"] for records in rows.values() for r in records})
    kinds = sorted({k for records in rows.values() for k in aggregate(records)["infractions"]})
    lines = [
        "| row | episodes | "
        + " | ".join(ends)
        + " | RC | IS | "
        + " | ".join(f"inf: {k}" for k in kinds)
        + " |",
        "|---|" + "---:|" * (1 + len(ends) + 2 + len(kinds)),
    ]
    for name, records in rows.items():
        a = aggregate(records)
        counted = [str(sum(r["outcome"] == e for r in records)) for e in ends]
        hits = [str(a["infractions"].get(k, 0)) for k in kinds]
        lines.append(
            f"| {name} | {a['episodes']} | {' | '.join(counted)} | {a['rc']:.2f} | "
            f"{a['is']:.3f} | {' | '.join(hits)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", type=Path, help="one lever file per pipeline seed")
    parser.add_argument("--what", required=True, help="what the runs are (recorded)")
    parser.add_argument("--machine", default="", help="the machine and its load (recorded)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here")
    parser.add_argument(
        "--orders",
        default="",
        help="reseed levers to pool with the paper's rows as draws of one recipe (reseed1,reseed2)",
    )
    parser.add_argument(
        "--outcomes", action="store_true", help="also print how each row's episodes ended"
    )
    args = parser.parse_args(argv)
    orders = [name for name in args.orders.split(",") if name]
    try:
        runs = [json.loads(p.read_text()) for p in args.results]
        pooled = lever_seeds.recompute(runs, orders)
        table = lever_results.lever_table(pooled)
        cross = lever_results.cross_table(pooled)
    except (ValueError, FileNotFoundError, json.JSONDecodeError) as err:
        parser.error(str(err))
    doc = {
        "format": lever_seeds.FORMAT,
        "version": 1,
        "what": args.what,
        "machine": args.machine,
        "git_head": git_head(),
        "command": ["benchmarks/summarize_lever_seeds.py", *(argv or sys.argv[1:])],
        "sources": [str(p) for p in args.results],
        "pipeline_seeds": [r["seed"] for r in runs],
        "orders": orders,
        "table": table,
        **({"cross_table": cross} if cross else {}),
    }
    if args.out is not None:
        atomic_write_json(args.out, doc, indent=2)
    print(table)
    if cross:
        print("\n" + cross)
    if args.outcomes:
        print("\n" + outcomes_table(pooled["rows"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
