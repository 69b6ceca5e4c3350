"""`vlaad levers` results of runs that differ only in their pipeline seed, pooled into one table.

One lever file holds one pipeline seed: one collection, scorer, pretrained checkpoint and
fine-tuning set. `pool` takes the files of several seeds (same policy, preset, evaluation routes
and episode seeds; each its own pipeline seed) and keeps the rows and cells every file has. Each
(pipeline seed, route) is its own pairing unit: its routes are renamed ``s<seed>:<route>``, so
`lever_results.lever_table` pairs a cell with its control within one seed's route and never across
seeds, and nothing is averaged across seeds before a test. The per-seed training details (steps,
risk movement) stay in the per-seed files; the pooled cells do not repeat them.

``benchmarks/summarize_lever_seeds.py`` writes the pooled file (format `FORMAT`: its sources and
the table); the README's test recomputes the table from the sources.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from vlaad_plugin.closedloop.seeds import check_comparable, pooled_rows, shared_rows
from vlaad_plugin.pipeline import lever_results

__all__ = ["FORMAT", "pool"]

FORMAT = "vlaad-lever-seeds"
# what a cell must be, the same in every run, to be pooled (training details stay per seed)
_CELL_KEYS = ("lever", "row", "control", "paper_row")


def _as_run(results: Mapping[str, Any]) -> dict[str, Any]:
    """A lever file as `closedloop.seeds` reads a run: its pipeline seed under ``config``."""
    return {**results, "config": {**results.get("config", {}), "seed": results.get("seed")}}


def pool(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The pooled lever results of ``runs`` (one lever file per pipeline seed): the cells every
    file has (the same lever, the same control), with the reference rows they are compared with;
    `lever_results.lever_table` prints it."""
    bad = [i for i, r in enumerate(runs) if r.get("format") != lever_results.FORMAT]
    if bad:
        raise ValueError(
            f"inputs {bad} are not {lever_results.FORMAT!r} files (vlaad levers --publish)"
        )
    as_runs = [_as_run(r) for r in runs]
    check_comparable(as_runs)
    cells = {
        cell: {k: meta[k] for k in _CELL_KEYS}
        for cell, meta in runs[0]["cells"].items()
        if all(
            cell in run["cells"] and all(run["cells"][cell][k] == meta[k] for k in _CELL_KEYS)
            for run in runs
        )
    }
    if not cells:
        raise ValueError("the runs share no lever cell")
    shared = shared_rows(as_runs)
    reference = [n for n in shared if n.startswith(f"{lever_results.PAPER}/")]
    names = [*reference, *(n for n in cells if n in shared)]
    rows = pooled_rows(as_runs, names)
    routes = [{**r, "name": f"s{run['seed']}:{r['name']}"} for run in runs for r in run["routes"]]
    return {
        "rows": rows,
        "cells": cells,
        "routes": routes,
        "seeds": list(runs[0]["seeds"]),
        "pipeline_seeds": [r["seed"] for r in runs],
    }
