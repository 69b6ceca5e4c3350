"""Every closed-loop table in the README is regenerated from the committed results files.

For each ``docs/results/<policy>-<preset>.json`` (written by ``vlaad report RUN/results.json
--write docs/results``), the method table and the Wilcoxon table are recomputed from its
per-episode records (`closedloop.tables`) and must appear verbatim in README.md. Print them with
``./run vlaad report docs/results/<policy>-<preset>.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vlaad_plugin.closedloop import seeds, tables
from vlaad_plugin.closedloop.published import load_results
from vlaad_plugin.closedloop.report import FORMAT as RESULTS_FORMAT
from vlaad_plugin.pipeline import levers

ROOT = Path(__file__).resolve().parents[1]


def _is_closedloop(path: Path) -> bool:
    """A closed-loop results file (the other files there hold scorer, camera or lever figures)."""
    data = json.loads(path.read_text())
    return isinstance(data, dict) and data.get("format") == RESULTS_FORMAT


RESULT_FILES = [p for p in sorted((ROOT / "docs" / "results").glob("*.json")) if _is_closedloop(p)]


def test_results_files_are_committed():
    if not RESULT_FILES:
        pytest.skip(
            "no docs/results/*.json yet: they are committed after the closed-loop tables are "
            "re-measured (vlaad report RUN/results.json --write docs/results)"
        )


@pytest.mark.parametrize("path", RESULT_FILES, ids=[p.stem for p in RESULT_FILES])
def test_readme_shows_the_tables_its_results_file_regenerates(path):
    readme = (ROOT / "README.md").read_text()
    results = load_results(path)
    for name, table in (
        ("method table", tables.method_table(results)),
        ("Wilcoxon table", tables.wilcoxon_table(results)),
    ):
        assert table in readme, (
            f"README.md does not show the {name} that {path.relative_to(ROOT)} regenerates; "
            f"print it with `./run vlaad report {path.relative_to(ROOT)}`:\n{table}"
        )


LEVER_FILES = [
    p
    for p in sorted((ROOT / "docs" / "results").glob("*.json"))
    if json.loads(p.read_text()).get("format") == levers.FORMAT
]


@pytest.mark.parametrize("path", LEVER_FILES, ids=[p.stem for p in LEVER_FILES])
def test_readme_shows_the_lever_table_its_results_file_regenerates(path):
    readme = (ROOT / "README.md").read_text()
    table = levers.lever_table(json.loads(path.read_text()))
    assert table in readme, (
        f"README.md does not show the lever table that {path.relative_to(ROOT)} regenerates:\n"
        f"{table}"
    )


SEED_FILES = [
    p
    for p in sorted((ROOT / "docs" / "results").glob("*.json"))
    if json.loads(p.read_text()).get("format") == seeds.FORMAT
]


@pytest.mark.parametrize("path", SEED_FILES, ids=[p.stem for p in SEED_FILES])
def test_readme_shows_the_pooled_seeds_its_published_runs_regenerate(path):
    doc = json.loads(path.read_text())
    sources = [r["results"] for r in doc["runs"]]
    assert all(s.startswith("docs/results/") for s in sources), "pool the published files"
    pooled = seeds.pool([load_results(ROOT / s) for s in sources], sources)
    assert json.loads(json.dumps(pooled["pooled"])) == doc["pooled"]
    table = seeds.seeds_table(pooled)
    assert table in (ROOT / "README.md").read_text(), (
        f"README.md does not show the pooled tables that {path.relative_to(ROOT)} regenerates:\n"
        f"{table}"
    )
