"""`vlaad levers` results of runs that differ only in their pipeline seed, pooled into one table.

One lever file holds one pipeline seed: one collection, scorer, pretrained checkpoint and
fine-tuning set. `pool` takes the files of several seeds (same policy, preset, evaluation routes
and episode seeds; each its own pipeline seed) and keeps the rows and cells every file has. Each
(pipeline seed, route) is its own pairing unit: its routes are renamed ``s<seed>:<route>``, so
`lever_results.lever_table` pairs a cell with its control within one seed's route and never across
seeds, and nothing is averaged across seeds before a test. The per-seed training details (steps,
risk movement) stay in the per-seed files; the pooled cells do not repeat them.

`orders` goes one step further for the levers that only reseed the fine-tune (``reseed1``,
``reseed2``): it takes the paper recipe's rows and theirs as draws of one recipe, each (order,
pipeline seed, route) its own pairing unit, so a table says what the recipe does over every draw
of the fine-tune rather than over one checkpoint.

``benchmarks/summarize_lever_seeds.py`` writes the pooled file (format `FORMAT`: its sources, the
reseed levers it pools as orders and the table); the README's test recomputes the table from the
sources.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from vlaad_plugin.closedloop.seeds import check_comparable, pooled_rows, shared_rows
from vlaad_plugin.pipeline import lever_results
from vlaad_plugin.pipeline.lever_spec import ATOMS, LEVER_ROWS

__all__ = ["FORMAT", "ORDERS", "orders", "pool", "recompute"]

FORMAT = "vlaad-lever-seeds"
ORDERS = "orders"
"""The lever name of the rows `orders` pools: the paper's recipe over its fine-tuning orders."""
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
    fresh = [r.get("fresh_routes") for r in runs]
    if len(set(fresh)) > 1:
        raise ValueError(f"the runs were evaluated on other route sets (--fresh-routes {fresh})")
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
        "fresh_routes": fresh[0],
    }


def orders(results: Mapping[str, Any], levers: Sequence[str]) -> dict[str, Any]:
    """The paper recipe's fine-tuned rows of ``results`` (one lever file, or `pool`'s) and the same
    rows of each reseed lever in ``levers``, as draws of one recipe: cells ``orders/<row>``,
    compared with ``orders/finetune_no_token``; each route of order k renamed ``o<k>:<route>``
    (the paper's order is 0), so a cell is paired with its control within one draw only.
    `lever_results.lever_table` prints it, with the MIL row against the placebo row."""
    offsets = {}
    for name in levers:
        if set(ATOMS.get(name, {})) != {"seed_offset"}:
            reseeds = [n for n, f in ATOMS.items() if set(f) == {"seed_offset"}]
            raise ValueError(f"orders: {name!r} is not a reseed lever; expected {reseeds}")
        offsets[name] = ATOMS[name]["seed_offset"]
    if not offsets:
        raise ValueError("orders: expected at least one reseed lever")
    draws = {lever_results.PAPER: 0, **offsets}
    kinds = [
        kind
        for kind, (row, _) in LEVER_ROWS.items()
        if kind != "baseline" and all(f"{d}/{row}" in results["rows"] for d in draws)
    ]
    if "no_token" not in kinds:
        missing = [d for d in draws if f"{d}/finetune_no_token" not in results["rows"]]
        raise ValueError(f"orders: no finetune_no_token row for {missing}")
    rows: dict[str, list[dict[str, Any]]] = {}
    cells: dict[str, dict[str, Any]] = {}
    for kind in kinds:
        name = f"{ORDERS}/{LEVER_ROWS[kind][0]}"
        rows[name] = [
            {**rec, "route": f"o{k}:{rec['route']}"}
            for draw, k in draws.items()
            for rec in results["rows"][f"{draw}/{LEVER_ROWS[kind][0]}"]
        ]
        control = f"{ORDERS}/finetune_no_token"
        cells[name] = {"lever": ORDERS, "row": kind, "control": control, "paper_row": name}
    return {
        "rows": rows,
        "cells": cells,
        "routes": [
            {**r, "name": f"o{k}:{r['name']}"} for k in draws.values() for r in results["routes"]
        ],
        "seeds": list(results["seeds"]),
        "pipeline_seeds": list(results.get("pipeline_seeds") or [results.get("seed")]),
        "orders": list(draws.values()),
        "fresh_routes": results.get("fresh_routes"),
    }


def recompute(runs: Sequence[Mapping[str, Any]], reseeds: Sequence[str] = ()) -> dict[str, Any]:
    """What a pooled file's table is printed from: `pool` of its sources, then `orders` over the
    reseed levers it names (none: the pooled cells as they are)."""
    pooled = pool(runs)
    return orders(pooled, reseeds) if reseeds else pooled
