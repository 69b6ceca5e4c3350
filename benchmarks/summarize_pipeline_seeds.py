"""Pool `vlaad demo` runs that differ only in their pipeline seed into one result file.

    ./run python benchmarks/summarize_pipeline_seeds.py docs/results/A.json docs/results/B.json \
        docs/results/C.json --what "what the runs are" --out docs/results/NAME.json

Each input is a results.json, a run directory or a published file (`published.load_results`
validates it); `vlaad_plugin.closedloop.seeds` says what is pooled and how. Prints the per-run
and pooled tables (`seeds.seeds_table`, which the README shows verbatim for a file under
docs/results/, recomputed there from the inputs as recorded: publish the runs first).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop import seeds
from vlaad_plugin.closedloop.published import load_results
from vlaad_plugin.pipeline.report import git_head


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="the results of each pipeline seed")
    parser.add_argument("--what", required=True, help="what the runs are (recorded)")
    parser.add_argument("--machine", default="", help="the machine and its load (recorded)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here")
    args = parser.parse_args(argv)
    try:
        doc = seeds.pool([load_results(p) for p in args.results], args.results)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    doc = {
        "what": args.what,
        "machine": args.machine,
        "git_head": git_head(),
        "command": ["benchmarks/summarize_pipeline_seeds.py", *(argv or sys.argv[1:])],
        **doc,
    }
    if args.out is not None:
        atomic_write_json(args.out, doc, indent=2)
    print(seeds.seeds_table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
