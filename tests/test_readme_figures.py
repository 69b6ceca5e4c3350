"""Every closed-loop table in the README is regenerated from the committed results files.

For each ``docs/results/<policy>-<preset>.json`` (written by ``vlaad report RUN/results.json
--write docs/results``), the method table and the Wilcoxon table are recomputed from its
per-episode records (`closedloop.tables`) and must appear verbatim in README.md. Print them with
``./run vlaad report docs/results/<policy>-<preset>.json``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from benchmark_scripts import benchmark

from vlaad_plugin.adapters.shield import SAFE_ACTIONS
from vlaad_plugin.closedloop import seeds, tables
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.published import load_results
from vlaad_plugin.closedloop.report import FORMAT as RESULTS_FORMAT
from vlaad_plugin.pipeline import lever_results, lever_seeds
from vlaad_plugin.pipeline.diagnosis import DiagnosisConfig
from vlaad_plugin.sim.oracle import OracleConfig

ROOT = Path(__file__).resolve().parents[1]


def _is_closedloop(path: Path) -> bool:
    """A closed-loop results file (the other files there hold scorer, camera or lever figures)."""
    data = json.loads(path.read_text())
    return isinstance(data, dict) and data.get("format") == RESULTS_FORMAT


RESULT_FILES = [p for p in sorted((ROOT / "docs" / "results").glob("*.json")) if _is_closedloop(p)]


def _results_files(fmt: str) -> list[Path]:
    """The committed results files of one format (``"format"`` key)."""
    paths = sorted((ROOT / "docs" / "results").glob("*.json"))
    return [p for p in paths if json.loads(p.read_text()).get("format") == fmt]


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


LEVER_FILES = _results_files(lever_results.FORMAT)


@pytest.mark.parametrize("path", LEVER_FILES, ids=[p.stem for p in LEVER_FILES])
def test_readme_shows_the_lever_table_its_results_file_regenerates(path):
    readme = (ROOT / "README.md").read_text()
    table = lever_results.lever_table(json.loads(path.read_text()))
    assert table in readme, (
        f"README.md does not show the lever table that {path.relative_to(ROOT)} regenerates:\n"
        f"{table}"
    )


def test_readme_shows_the_step_budget_table_its_lever_files_regenerate():
    """The table of `benchmarks/risk_step_bound.py` over the files its README command names."""
    readme = (ROOT / "README.md").read_text()
    start = readme.index("benchmarks/risk_step_bound.py tfpp-quick")
    files = re.findall(r"tfpp-quick-levers[\w-]*\.json", readme[start : readme.index("```", start)])
    assert len(files) >= 10, files
    bound = benchmark("risk_step_bound")
    results = [json.loads((ROOT / "docs" / "results" / f).read_text()) for f in files]
    table = bound.grouped_table([c for r in results for c in bound.risk_cells(r)])
    assert table in readme, f"README.md does not show the step-budget table:\n{table}"


LEVER_SEED_FILES = _results_files(lever_seeds.FORMAT)


@pytest.mark.parametrize("path", LEVER_SEED_FILES, ids=[p.stem for p in LEVER_SEED_FILES])
def test_readme_shows_the_pooled_lever_table_its_sources_regenerate(path):
    doc = json.loads(path.read_text())
    assert all(s.startswith("docs/results/") for s in doc["sources"]), "pool the published files"
    runs = [json.loads((ROOT / s).read_text()) for s in doc["sources"]]
    pooled = lever_seeds.recompute(runs, doc.get("orders", ()))
    table = lever_results.lever_table(pooled)
    assert table == doc["table"]
    if "cross_table" in doc:  # MIL vs placebo, a combined lever vs its base (summarize prints it)
        cross = lever_results.cross_table(pooled)
        assert cross == doc["cross_table"] and cross in (ROOT / "README.md").read_text(), cross
    assert table in (ROOT / "README.md").read_text(), (
        f"README.md does not show the pooled lever table {path.relative_to(ROOT)} regenerates:\n"
        f"{table}"
    )


SEED_FILES = _results_files(seeds.FORMAT)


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


TIMING_FILES = sorted((ROOT / "docs" / "results").glob("shield-timing-*.json"))
TIMING_TABLE = [
    ("TF++", "tfpp-quick-policy-scorer-expert-oracle"),
    ("TF++", "tfpp-quick-policy-scorer-expert-token"),
    ("TF++", "tfpp-quick-policy-scorer-follow-oracle"),
    ("TF++", "tfpp-quick-diagnosis-stopbrake-oracle"),
    ("SB3", "sb3-quick-diagnosis-expert-token"),
    ("SB3", "sb3-quick-diagnosis-expert-oracle"),
    ("SB3", "sb3-quick-diagnosis-stopbrake-token"),
    ("ACT", "lerobot-quick-diagnosis-expert-token"),
    ("ACT", "lerobot-quick-diagnosis-expert-oracle"),
    ("ACT", "lerobot-quick-diagnosis-stopbrake-oracle"),
]
"""The README's shield-timing table: (label, file stem after ``shield-timing-``), in order."""


@pytest.mark.parametrize("path", TIMING_FILES, ids=[p.stem for p in TIMING_FILES])
def test_shield_timing_files_agree_with_their_runs_published_rows(path):
    """``shield-timing-<results stem>-<token|oracle>[-kept].json`` probes a row of
    ``<results stem>.json``: its baseline and shield rows are that file's, its placebo row is
    its own records'."""
    doc = json.loads(path.read_text())
    stem, kind = path.stem.removeprefix("shield-timing-").removesuffix("-kept").rsplit("-", 1)
    row = {"token": "baseline_shield", "oracle": "baseline_oracle_shield"}[kind]
    assert doc["row"] == row and doc["keep_times"] == path.stem.endswith("-kept")
    results = load_results(ROOT / "docs" / "results" / f"{stem}.json")
    assert doc["safe_action"] == results["config"]["preset"]["shield_action"]
    for name in ("baseline", row):
        assert doc["rows"][name] == json.loads(json.dumps(aggregate(results["rows"][name])))
    assert doc["rows"]["placebo"] == json.loads(json.dumps(aggregate(doc["placebo_records"])))
    if doc["keep_times"]:  # the replay of the row's own times is the row
        assert doc["rows"]["placebo"] == doc["rows"][row]


FRESH_FILES = sorted((ROOT / "docs" / "results").glob("fresh-routes-*.json"))
FRESH_TABLE = [
    ("TF++", "tfpp-quick-policy-scorer-expert"),
    ("TF++", "tfpp-quick-policy-scorer-follow"),
    ("TF++", "tfpp-quick-diagnosis-stopbrake"),
    ("SB3", "sb3-quick-diagnosis-expert"),
    ("SB3", "sb3-quick-diagnosis-follow"),
    ("ACT", "lerobot-quick-diagnosis-expert"),
    ("ACT", "lerobot-quick-diagnosis-follow"),
]
"""The README's fresh-routes table: (label, file stem after ``fresh-routes-``), in order."""
FRESH_SEEDS = [(f"TF++ seed {n}", f"tfpp-quick-vehicle-expert-seed{n}") for n in range(3)]
"""The README's fresh-routes table of the expert shield at three pipeline seeds."""
FRESH_POOLED = [("TF++ seeds 0-2", stem) for _, stem in FRESH_SEEDS]
"""The same files pooled (``--pool``): (pipeline seed, route) pairs."""
FRESH_HOLD = [
    (f"TF++ seed {n}, hold 0.1 s", f"tfpp-quick-vehicle-expert-hold01-seed{n}") for n in range(3)
]
"""The same three seeds with a 0.1 s minimum hold (``--shield-hold 0.1``)."""
FRESH_HOLD_POOLED = [("TF++ seeds 0-2, hold 0.1 s", stem) for _, stem in FRESH_HOLD]
ORACLES = (("lookahead", "oracle-lookahead"), ("constant velocity", "oracle-cv"))
FRESH_ORACLE = [
    (f"TF++ seed {n}, {label}", f"tfpp-quick-{kind}-expert-seed{n}")
    for label, kind in ORACLES
    for n in range(3)
]
"""The lookahead and constant-velocity oracle shields on the same checkpoints, fresh routes."""
FRESH_ORACLE_POOLED = [
    (f"TF++ seeds 0-2, {label}", f"tfpp-quick-{kind}-expert-seed{n}")
    for label, kind in ORACLES
    for n in range(3)
]
SWEEP_TABLE = [(f"TF++ seed {n}", f"tfpp-quick-vehicle-expert-seed{n}") for n in range(3)]
"""The README's threshold sweeps on the fresh routes (``--sweep``: ``sweep-<results stem>``)."""
SWEEP_POOLED = [("TF++ seeds 0-2", stem) for _, stem in SWEEP_TABLE]
SWEEP_TAKEOVER = [
    (
        f"TF++ seed {n}, takeover after 5 ticks",
        f"tfpp-quick-oracle-lookahead-expert-seed{n}+takeover",
    )
    for n in range(3)
] + [
    ("TF++ seed 0, takeover after 10 ticks", "tfpp-quick-oracle-lookahead-expert-seed0+takeover10")
]
"""The takeover oracle's shield (``--oracle model:takeover,...``) on the lookahead runs'
checkpoints, fresh routes: ``sweep-<results stem>+<tag>.json``."""
SWEEP_TAKEOVER_POOLED = [("TF++ seeds 0-2, takeover", stem) for _, stem in SWEEP_TAKEOVER[:3]]


def _rerun_sweeps(pooled: bool, labelled) -> list[tuple[str, str]]:
    """(label, results stem + tag) of the re-run constant-velocity checkpoints' sweeps, three
    pipeline seeds per ``(label, tag)``: one label per seed, or (``pooled``) one for all three."""
    return [
        (
            f"TF++ {'seeds 0-2' if pooled else f'seed {n}'}, {label}",
            f"tfpp-quick-oracle-cv-expert-rerun-seed{n}+{tag}",
        )
        for label, tag in labelled
        for n in range(3)
    ]


BRAKES = (
    ("brake filter", "brake"),
    ("brake filter, others on their routes", "brake-route"),
    ("brake filter, braking as the safe action", "brake-brake"),
    ("brake filter, the roadside by the env's rule", "brake-closest"),
    ("brake filter, braking in lane", "brake-lane"),
    ("brake filter, or driving on in lane", "brake-cruise"),
)
SWEEP_BRAKE = _rerun_sweeps(False, BRAKES)
"""The brake filter's shield (``--oracle model:brake,...``, ``--hold 1``) on the re-run
constant-velocity checkpoints, routes from 9600000: ``sweep-<results stem>+<tag>.json``."""
SWEEP_BRAKE_POOLED = _rerun_sweeps(True, BRAKES)
FT_LABEL = "brake filter behind the no-token fine-tune"
SWEEP_BRAKE_FT = _rerun_sweeps(False, [(FT_LABEL, "brake-ft")])
"""The same brake filter with the run's no-token fine-tune driving (``--policy
finetune_no_token``): ``sweep-<results stem>+brake-ft.json``."""
SWEEP_BRAKE_FT_POOLED = _rerun_sweeps(True, [(FT_LABEL, "brake-ft")])
CRUISE_ROUTES = (
    ("driving on, routes from 9800000", "brake-cruise-select"),
    ("driving on, routes from 9600000", "brake-cruise-late"),
    ("driving on, routes from 9400000", "brake-cruise-unseen"),
)
SWEEP_CRUISE = _rerun_sweeps(False, CRUISE_ROUTES)
"""The brake filter with driving on as a second way out (``escape:brake_or_cruise``) at late
thresholds: chosen on the routes from 9800000, tested on those from 9600000 and 9400000."""
SWEEP_CRUISE_POOLED = _rerun_sweeps(True, CRUISE_ROUTES)
SWEEP_FILES = sorted((ROOT / "docs" / "results").glob("sweep-*.json"))


@pytest.mark.parametrize("path", SWEEP_FILES, ids=[p.stem for p in SWEEP_FILES])
def test_sweep_files_recompute_from_their_records(path):
    """``sweep-<results stem>.json`` drives that run's shields at fixed thresholds (rows
    ``ROW@T``) on fresh routes; its rows, overrides and tests recompute from its records."""
    from vlaad_plugin.closedloop.shield_metrics import horizon_ticks, intervention_summary
    from vlaad_plugin.closedloop.stats import compare_rows

    doc = json.loads(path.read_text())
    stem, tagged, _ = path.stem.removeprefix("sweep-").partition("+")  # "+TAG": another oracle
    results = load_results(ROOT / "docs" / "results" / f"{stem}.json")
    cal = results["config"]["diagnosis"]["shield_calibration"]
    # --action: another safe action, only in a tagged file
    assert doc["safe_action"] == cal["config"]["shield_action"] or (
        tagged and doc["safe_action"] in SAFE_ACTIONS
    )
    assert not {r["name"] for r in doc["routes"]} & {r["name"] for r in results["routes"]}
    own = dict(DiagnosisConfig.from_dict(cal["config"]).oracle())
    # --policy: another of the run's no-token policies drives, only in a tagged file
    assert doc.get("policy", "pretrained") == "pretrained" or (
        tagged and doc["policy"] == "finetune_no_token"
    )
    if tagged:  # --oracle: a valid oracle other than the run's
        assert doc["oracle"] != own and OracleConfig(**doc["oracle"])
    else:  # files before --oracle have none: the run's own
        assert doc.get("oracle", own) == own
    for row, threshold in doc["thresholds"].items():
        assert row.split("@")[0] in results["rows"] and row == f"{row.split('@')[0]}@{threshold:g}"
    horizon = horizon_ticks(results["config"]["rollout"]["control_hz"])
    for name, recs in doc["records"].items():
        assert doc["rows"][name] == json.loads(json.dumps(aggregate(recs)))
        if name != "baseline":
            found = intervention_summary(recs, doc["records"]["baseline"], horizon)
            assert doc["interventions"][name] == json.loads(json.dumps(found))
    pairs = [(row, "baseline") for row in doc["thresholds"]]
    assert doc["wilcoxon"] == json.loads(json.dumps(compare_rows(doc["records"], pairs=pairs)))


@pytest.mark.parametrize("path", FRESH_FILES, ids=[p.stem for p in FRESH_FILES])
def test_fresh_routes_files_recompute_from_their_records(path):
    """``fresh-routes-<results stem>.json`` drives the shields of ``<results stem>.json`` at its
    calibrated thresholds on other routes; its rows and tests recompute from its records."""
    from vlaad_plugin.closedloop.stats import compare_rows

    doc = json.loads(path.read_text())
    results = load_results(
        ROOT / "docs" / "results" / f"{path.stem.removeprefix('fresh-routes-')}.json"
    )
    cal = results["config"]["diagnosis"]["shield_calibration"]
    kinds = {"baseline_shield": "token", "baseline_oracle_shield": "oracle"}
    assert doc["thresholds"] == {row: cal[kinds[row]]["used"] for row in doc["thresholds"]}
    assert doc["safe_action"] == cal["config"]["shield_action"]
    assert not {r["name"] for r in doc["routes"]} & {r["name"] for r in results["routes"]}
    for name, recs in doc["records"].items():
        assert doc["rows"][name] == json.loads(json.dumps(aggregate(recs)))
    pairs = [(row, "baseline") for row in doc["thresholds"]]
    assert doc["wilcoxon"] == json.loads(json.dumps(compare_rows(doc["records"], pairs=pairs)))


@pytest.mark.parametrize(
    ("script", "prefix", "labelled", "printer"),
    [
        ("probe_shield_timing", "shield-timing", TIMING_TABLE, "table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_TABLE, "table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_SEEDS, "table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_POOLED, "pooled_table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_HOLD, "table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_HOLD_POOLED, "pooled_table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_ORACLE, "table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_ORACLE_POOLED, "pooled_table"),
        ("probe_fresh_routes", "fresh-routes", FRESH_ORACLE_POOLED, "scenario_tables"),
        ("probe_fresh_routes", "sweep", SWEEP_TABLE, "table"),
        ("probe_fresh_routes", "sweep", SWEEP_POOLED, "pooled_table"),
        ("probe_fresh_routes", "sweep", SWEEP_TAKEOVER, "table"),
        ("probe_fresh_routes", "sweep", SWEEP_TAKEOVER_POOLED, "pooled_table"),
        ("probe_fresh_routes", "sweep", SWEEP_TAKEOVER_POOLED, "scenario_tables"),
        ("probe_fresh_routes", "sweep", SWEEP_BRAKE, "table"),
        ("probe_fresh_routes", "sweep", SWEEP_BRAKE_POOLED, "pooled_table"),
        ("probe_fresh_routes", "sweep", SWEEP_BRAKE_POOLED, "scenario_tables"),
        ("probe_fresh_routes", "sweep", SWEEP_BRAKE_FT, "table"),
        ("probe_fresh_routes", "sweep", SWEEP_BRAKE_FT_POOLED, "pooled_table"),
        ("probe_fresh_routes", "sweep", SWEEP_BRAKE_FT_POOLED, "scenario_tables"),
        ("probe_fresh_routes", "sweep", SWEEP_CRUISE, "table"),
        ("probe_fresh_routes", "sweep", SWEEP_CRUISE_POOLED, "pooled_table"),
        ("probe_fresh_routes", "sweep", SWEEP_CRUISE_POOLED, "scenario_tables"),
    ],
    ids=[
        "timing",
        "fresh",
        "fresh-seeds",
        "fresh-pooled",
        "fresh-hold",
        "fresh-hold-pooled",
        "fresh-oracle",
        "fresh-oracle-pooled",
        "fresh-oracle-scenarios",
        "sweep",
        "sweep-pooled",
        "sweep-takeover",
        "sweep-takeover-pooled",
        "sweep-takeover-scenarios",
        "sweep-brake",
        "sweep-brake-pooled",
        "sweep-brake-scenarios",
        "sweep-brake-ft",
        "sweep-brake-ft-pooled",
        "sweep-brake-ft-scenarios",
        "sweep-cruise",
        "sweep-cruise-pooled",
        "sweep-cruise-scenarios",
    ],
)
def test_readme_shows_the_probe_tables(script, prefix, labelled, printer):
    bench = benchmark(script)
    docs = ROOT / "docs" / "results"
    found = [
        (label, json.loads((docs / f"{prefix}-{s}.json").read_text())) for label, s in labelled
    ]
    table = getattr(bench, printer)(found)
    readme = (ROOT / "README.md").read_text()
    assert table in readme, f"README.md does not show the {prefix} table:\n{table}"
    for label, stem in labelled:  # and the command that prints it
        assert f"{label}=docs/results/{prefix}-{stem}.json" in readme


GATE_CHOICE = [
    (f"TF++ seeds 0-2, {label}", f"{prefix}-tfpp-quick-{kind}-expert-seed{n}{tag}")
    for label, prefix, kind, tag in (
        ("constant velocity", "fresh-routes", "oracle-cv", ""),
        ("lookahead", "fresh-routes", "oracle-lookahead", ""),
        ("takeover", "sweep", "oracle-lookahead", "+takeover"),
        ("token shield runs", "fresh-routes", "vehicle", ""),
    )
    for n in range(3)
]
"""The probes the README's road gates are chosen on (``--choose-gate``): the fresh routes."""


def _gate_files(label: str, stem: str) -> list[tuple[str, str]]:
    return [(label, stem.format(n=n)) for n in range(3)]


CV_EVAL = _gate_files(
    "TF++ seeds 0-2, constant velocity, evaluation routes", "tfpp-quick-oracle-cv-expert-seed{n}"
)
LA_EVAL = _gate_files(
    "TF++ seeds 0-2, lookahead, evaluation routes", "tfpp-quick-oracle-lookahead-expert-seed{n}"
)
RERUN_EVAL = _gate_files(
    "TF++ seeds 0-2, constant velocity, re-run, evaluation routes",
    "tfpp-quick-oracle-cv-expert-rerun-seed{n}",
)
CV_NEW = _gate_files(
    "TF++ seeds 0-2, constant velocity, re-run, routes from 9600000",
    "fresh-routes-tfpp-quick-oracle-cv-expert-rerun-seed{n}",
)
GATE_TABLES = [
    ("choose", GATE_CHOICE, "road", None),
    ("choose", GATE_CHOICE, "scenario", None),
    ("gate", CV_EVAL, "road", ["intersection", "roundabout"]),
    ("gate", LA_EVAL, "road", ["roundabout"]),
    ("gate", CV_EVAL, "scenario", ["highway"]),
    ("choose", CV_EVAL + LA_EVAL, "road", None),
    ("pool", RERUN_EVAL + CV_NEW, "road", None),
    ("gate", RERUN_EVAL + CV_NEW, "road", ["intersection", "roundabout"]),
    ("gate", RERUN_EVAL + CV_NEW, "scenario", ["highway"]),
]
"""The README's gate tables: (what, the files as LABEL, stem, gate by, the gate or None)."""


@pytest.mark.parametrize(("what", "labelled", "by", "on"), GATE_TABLES)
def test_readme_shows_the_gate_tables_and_their_commands(what, labelled, by, on):
    bench = benchmark("probe_fresh_routes")
    docs = ROOT / "docs" / "results"
    found = bench.as_probes(
        [(label, json.loads((docs / f"{stem}.json").read_text())) for label, stem in labelled]
    )
    if what == "choose":
        table = bench.gate_choices(found, 0.1, by)
    elif what == "pool":
        table = bench.pooled_table(found)
    else:
        table = bench.pooled_table([(label, bench.gated(f, on, by)) for label, f in found])
    readme = (ROOT / "README.md").read_text()
    assert table in readme, f"README.md does not show the gate table:\n{table}"
    flat = " ".join(readme.replace("\\\n", " ").split())
    for label, stem in labelled:
        assert f"{label}=docs/results/{stem}.json" in flat
    if what != "pool":
        option = "--choose-gate 0.1" if on is None else f"--gate {'+'.join(on)}"
        assert option + (" --gate-by scenario" if by == "scenario" else "") in flat


SCENARIO_TABLES = [
    [f"tfpp-quick-{kind}-expert-seed{n}" for n in range(3)]
    for kind in ("vehicle", "oracle-lookahead", "oracle-cv")
]
"""The README's per-scenario tables: the published files each pools (``vlaad report ...
--scenarios``)."""


@pytest.mark.parametrize("stems", SCENARIO_TABLES, ids=[s[0] for s in SCENARIO_TABLES])
def test_readme_shows_the_per_scenario_tables_and_their_command(stems):
    docs = ROOT / "docs" / "results"
    table = tables.scenario_table(*[load_results(docs / f"{s}.json") for s in stems])
    readme = (ROOT / "README.md").read_text()
    assert table in readme, f"README.md does not show the per-scenario table:\n{table}"
    command = " ".join(f"docs/results/{s}.json" for s in stems) + " --scenarios"
    assert command in " ".join(readme.split()), f"README.md lacks `vlaad report {command}`"


CAMERA_TABLES = [
    ("cameras-matched-96", "cameras-highway-stock", "cameras-stock-range-heads"),
    ("cameras-highway-stock-scaling", "cameras-stock-range-heads-scaling"),
    ("cameras-stock-heads-full",),
]
"""The README's merged camera-benchmark tables: the result files each merges (same episodes;
``benchmarks/summarize_cameras.py A.json B.json``)."""


@pytest.mark.parametrize("stems", CAMERA_TABLES, ids=[s[-1] for s in CAMERA_TABLES])
def test_readme_shows_the_merged_camera_tables_and_their_command(stems):
    summarize = benchmark("summarize_cameras")
    docs = ROOT / "docs" / "results"
    merged = summarize.merge([json.loads((docs / f"{s}.json").read_text()) for s in stems], {})
    table = summarize.table(merged)
    readme = (ROOT / "README.md").read_text()
    indented = "\n".join("  " + line for line in table.splitlines())  # inside a bullet
    assert table in readme or indented in readme, f"README.md lacks the camera table:\n{table}"
    command = "summarize_cameras.py " + " ".join(f"docs/results/{s}.json" for s in stems)
    assert command in " ".join(readme.replace("\\\n", " ").split())


def test_readme_shows_the_recorded_oracle_table_and_the_row_validation_chose():
    compare = benchmark("compare_recorded_oracles")
    doc = json.loads((ROOT / "docs" / "results" / "scorer-recorded-oracles.json").read_text())
    readme = (ROOT / "README.md").read_text()
    assert compare.table(doc) in readme
    assert "benchmarks/compare_recorded_oracles.py cv=L/manifest.jsonl" in readme
    rows = doc["oracles"]
    chosen = max(rows, key=lambda name: rows[name]["val"]["window_ap"])
    assert chosen in ("cv+hold-route", "recorded-mean")  # the same oracle, recorded two ways
    assert "`cv+hold-route` (0.796, AUC 0.934), the row chosen there" in readme
    for key in ("window_auc", "window_ap"):  # one collection's mean = the two collections' mean
        mixed, recorded = rows["cv+hold-route"]["test"][key], rows["recorded-mean"]["test"][key]
        assert abs(mixed - recorded) < 1e-3


def test_readme_shows_the_oracle_target_table():
    summarize = benchmark("summarize_scorer_runs")
    doc = json.loads((ROOT / "docs" / "results" / "scorer-oracle-target-mean.json").read_text())
    readme = (ROOT / "README.md").read_text()
    assert summarize.table(doc) in readme
    rows = {
        name: run["variants"]["anticipation_mil"]["mean_std"] for name, run in doc["runs"].items()
    }
    assert rows["cv-target"]["window_ap"]["mean"] > rows["mean-target"]["window_ap"]["mean"]
