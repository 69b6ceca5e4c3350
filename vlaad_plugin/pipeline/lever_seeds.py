"""`vlaad levers` results of runs that differ only in their pipeline seed, pooled into one table.

One lever file holds one pipeline seed: one collection, scorer, pretrained checkpoint and
fine-tuning set. `pool` takes the files of several seeds (same policy, preset, evaluation routes
and episode seeds; each its own pipeline seed) and keeps the rows and cells every file has. Each
(pipeline seed, route) is its own pairing unit: its routes are renamed ``s<seed>:<route>``, so
`levers.lever_table` pairs a cell with its control within one seed's route and never across
seeds, and nothing is averaged across seeds before a test. The per-seed training details (steps,
risk movement) stay in the per-seed files; the pooled cells do not repeat them.

``benchmarks/summarize_lever_seeds.py`` writes the pooled file (format `FORMAT`: its sources and
the table); the README's test recomputes the table from the sources.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from vlaad_plugin.pipeline import levers

__all__ = ["FORMAT", "pool"]

FORMAT = "vlaad-lever-seeds"
# what a cell must be, the same in every run, to be pooled (training details stay per seed)
_CELL_KEYS = ("lever", "row", "control", "paper_row")


def _check(runs: Sequence[Mapping[str, Any]]) -> None:
    if len(runs) < 2:
        raise ValueError(
            f"pooling needs the lever files of two pipeline seeds or more, got {len(runs)}"
        )
    bad = [i for i, r in enumerate(runs) if r.get("format") != levers.FORMAT]
    if bad:
        raise ValueError(f"inputs {bad} are not {levers.FORMAT!r} files (vlaad levers --publish)")
    for key, what in (("policy", "policy"), ("preset", "preset"), ("seeds", "episode seeds")):
        values = [r[key] for r in runs]
        if any(v != values[0] for v in values):
            raise ValueError(f"the runs differ in their {what}: {values}")
    names = [sorted(r["name"] for r in run["routes"]) for run in runs]
    if any(n != names[0] for n in names):
        raise ValueError("the runs differ in their evaluation routes")
    seeds = [r["seed"] for r in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"each run needs its own pipeline seed, got {seeds}")


def pool(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The pooled lever results of ``runs`` (one lever file per pipeline seed): the cells every
    file has (the same lever, the same control), with the reference rows they are compared with;
    `levers.lever_table` prints it."""
    _check(runs)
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
    reference = [n for n in runs[0]["rows"] if n.startswith(f"{levers.PAPER}/")]
    names = [n for n in (*reference, *cells) if all(n in run["rows"] for run in runs)]
    rows: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    routes: list[dict[str, Any]] = []
    for run in runs:
        tag = f"s{run['seed']}:"
        for name in names:
            rows[name].extend({**r, "route": tag + str(r["route"])} for r in run["rows"][name])
        routes.extend({**r, "name": tag + str(r["name"])} for r in run["routes"])
    return {
        "rows": rows,
        "cells": cells,
        "routes": routes,
        "seeds": list(runs[0]["seeds"]),
        "pipeline_seeds": [r["seed"] for r in runs],
    }
