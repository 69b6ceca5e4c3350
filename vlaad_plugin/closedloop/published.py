"""`vlaad report`: publish a run's ``results.json`` and print the README's tables from it.

```
vlaad report runs/demo-quick/results.json --write docs/results   # -> docs/results/tfpp-quick.json
vlaad report docs/results/tfpp-quick.json                         # the tables, recomputed
vlaad report A.json B.json C.json --scenarios                     # + Col/km, DS per scenario
```

A *published* results file (``docs/results/<policy>-<preset>.json``) keeps the schema ``vlaad
demo`` writes (``vlaad-closedloop-results``): ``rows`` -> every per-episode record (route, seed, km, RC,
infractions, IS, DS, outcome, ...), ``wilcoxon`` -> entries with ``a``, ``b``, ``n``,
``n_nonzero``, ``W``, ``p``, ``method``, ``mean_diff`` and ``ci95``, ``ties``, ``summary``,
``routes``, ``seeds``, ``config``, ``versions`` and ``timings``. It drops only what is bulky and
not a figure (`DROPPED_RECORD_KEYS`: recorded frames, per-tick risk traces, each episode's
wall-clock timings and token cache counters) and is written as compact JSON. The summary, the tests and the ties
are recomputed from the records when publishing (a stored summary that disagrees with its
records is an error), and the tables printed are recomputed again from the file
(`tables.readme_tables`), so every number of the README can be regenerated from the file alone.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.report import build_results, validate_results
from vlaad_plugin.closedloop.stats import compare_rows, ties
from vlaad_plugin.closedloop.tables import readme_tables, scenario_table

__all__ = [
    "DROPPED_RECORD_KEYS",
    "add_arguments",
    "add_probe_arguments",
    "load_labelled",
    "print_labelled_table",
    "load_results",
    "write_probe",
    "publish",
    "published_name",
    "run",
    "write_published",
]

# Per-episode keys a published file leaves out: frames (arrays), per-tick risk traces, and the
# wall-clock / cache bookkeeping of an episode (the per-tick means stay in ``timings``).
DROPPED_RECORD_KEYS = ("frames", "risk", "timing_ms", "token_stats")


def load_results(path: str | os.PathLike) -> dict[str, Any]:
    """A results object from a ``results.json``, a published file or a run directory."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such results file (a run directory's results.json?)")
    results = json.loads(path.read_text())
    validate_results(results)
    return results


def load_labelled(items: Sequence[str]) -> list[tuple[str, Any]]:
    """``["LABEL=FILE", ...]`` -> ``[(label, the file's JSON), ...]``: the labelled sources of a
    benchmark's summary table (``--table``); ValueError for an item without both parts."""
    out = []
    for item in items:
        label, sep, path = item.partition("=")
        if not (sep and label and path):
            raise ValueError(f"expected LABEL=FILE, got {item!r}")
        out.append((label, json.loads(Path(path).read_text())))
    return out


def add_probe_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments every run probe of ``benchmarks/`` shares: ``RUN`` (optional with
    ``--table``), ``--table LABEL=FILE ...``, ``--workers`` and ``--out``."""
    parser.add_argument("run", type=Path, nargs="?", help="a finished vlaad demo run directory")
    parser.add_argument(
        "--table",
        nargs="+",
        metavar="LABEL=FILE",
        help="print the summary table of written probes (--out files) instead of probing",
    )
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")


def print_labelled_table(
    parser: argparse.ArgumentParser,
    items: Sequence[str],
    table: Callable[[list[tuple[str, Any]]], str],
) -> int:
    """Print ``table`` of the ``--table`` items (``parser.error`` on a malformed one); 0."""
    try:
        print(table(load_labelled(items)))
    except ValueError as err:
        parser.error(f"--table: {err}")
    return 0


def write_probe(
    out: str | os.PathLike | None,
    fmt: str,
    script: str,
    argv: Sequence[str],
    found: Mapping[str, Any],
) -> None:
    """Write a run probe's figures to ``out`` (its ``--out``; None: nothing), atomically, as
    ``{"format": fmt, "probe": "python <script> <argv>", **found}``."""
    if out is not None:
        command = " ".join([f"python {script}", *argv])
        atomic_write_json(out, {"format": fmt, "probe": command, **found})


def _close(a: Any, b: Any) -> bool:
    """Equal up to float rounding; None (how results.json stores NaN) equals NaN."""
    if a is None or b is None:
        return (a is None or (isinstance(a, float) and math.isnan(a))) and (
            b is None or (isinstance(b, float) and math.isnan(b))
        )
    if isinstance(a, float | int) and isinstance(b, float | int):
        a, b = float(a), float(b)
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def publish(results: Mapping[str, Any]) -> dict[str, Any]:
    """The published form of a results object (see the module docstring)."""
    validate_results(results)
    rows = {
        name: [{k: v for k, v in rec.items() if k not in DROPPED_RECORD_KEYS} for rec in records]
        for name, records in results["rows"].items()
    }
    out = build_results(
        rows,
        compare_rows(rows),
        routes=results["routes"],
        seeds=results["seeds"],
        config=results["config"],
        versions=results["versions"],
        policy=results.get("policy", "tfpp"),
        preset=results.get("preset", "custom"),
        timings=results.get("timings"),
    )
    stored = results.get("summary") or {}
    for name, row in out["summary"].items():
        if name in stored and not _close(row, stored[name]):
            raise ValueError(
                f"summary.{name}: the stored table row disagrees with its per-episode records "
                "(edited by hand, or written by another version?)"
            )
    out["ties"] = ties(rows)
    return out


def published_name(results: Mapping[str, Any]) -> str:
    """``<policy>-<preset>.json``, the file name under ``docs/results/``."""
    return f"{results.get('policy', 'tfpp')}-{results.get('preset', 'custom')}.json"


def write_published(results: Mapping[str, Any], target: str | os.PathLike) -> Path:
    """Write `publish(results)`; ``target`` is a directory (named by `published_name`) or a
    ``.json`` path."""
    target = Path(target)
    path = target if target.suffix == ".json" else target / published_name(results)
    data = publish(results)
    atomic_write_json(path, data, separators=(",", ":"), allow_nan=False)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "results",
        type=Path,
        nargs="+",
        help="a results.json, a run directory, or a published docs/results/<policy>-<preset>.json "
        "(several: with --scenarios only, their episodes pooled)",
    )
    parser.add_argument(
        "--scenarios",
        action="store_true",
        help="also print each row's Col/km and DS per scenario (tables.scenario_table)",
    )
    parser.add_argument(
        "--write",
        type=Path,
        default=None,
        metavar="DIR_OR_FILE",
        help="write the published file there (a directory gets <policy>-<preset>.json)",
    )


def run(args: argparse.Namespace) -> int:
    paths = list(args.results)
    try:
        if len(paths) > 1 and (args.write is not None or not args.scenarios):
            raise ValueError(
                f"{len(paths)} results files: several are pooled only for --scenarios "
                "(and never written with --write)"
            )
        results = [load_results(p) for p in paths]
        if args.write is not None:
            path = write_published(results[0], args.write)
            print(f"wrote {path}", file=sys.stderr)
            results = [load_results(path)]
        if len(results) == 1:
            print(readme_tables(results[0]), end="")
        if args.scenarios:
            print(("\n" if len(results) == 1 else "") + scenario_table(*results))
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad report: error: {err}", file=sys.stderr)
        return 2
    return 0
