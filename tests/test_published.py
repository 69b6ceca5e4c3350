"""`vlaad report` (`closedloop.published`) and the tables it prints (`closedloop.tables`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlaad_plugin.cli import main
from vlaad_plugin.closedloop import published as P
from vlaad_plugin.closedloop import report as R
from vlaad_plugin.closedloop import stats as S
from vlaad_plugin.closedloop import tables as T
from vlaad_plugin.closedloop.metrics import episode_record


def fake_results(n_routes: int = 6, n_seeds: int = 2) -> dict:
    rng = np.random.default_rng(0)
    rows = {}
    for k, name in enumerate(R.ROWS):
        rows[name] = [
            episode_record(
                route=f"merge/v3@{r}",
                seed=s,
                distance_m=float(rng.uniform(20, 200)) if r else 200.0,
                route_length_m=200.0,
                infractions=[{"type": "vehicle"}] if (r + s + k) % 3 == 0 and r else [],
                outcome="collision",
                risk=[0.1, 0.2] if k >= 2 else None,
            )
            for r in range(n_routes)
            for s in range(n_seeds)
        ]
    return R.build_results(
        rows,
        S.compare_rows(rows),
        routes=[{"name": f"merge/v3@{r}"} for r in range(n_routes)],
        seeds=list(range(n_seeds)),
        config={"preset": {"name": "test"}},
        versions={"numpy": np.__version__},
        policy="sb3",
        preset="unit",
    )


def test_tables_recompute_every_cell_from_the_records():
    results = fake_results()
    method = T.method_table(results).splitlines()
    assert method[0].startswith("| Method | km ↑ | Col/km ↓")
    assert len(method) == 2 + len(R.ROWS)
    base = results["summary"]["baseline"]
    assert method[2] == (
        f"| pretrained (baseline) | {base['km']:.3f} | {base['col_per_km']:.3f} | "
        f"{base['rc']:.2f} | {base['is']:.3f} | {base['ds']:.2f} |"
    )
    tests = {(t["a"], t["b"]): t for t in results["wilcoxon"]}
    t = tests[("finetune_vlaad_mil", "finetune_no_token")]
    line = next(ln for ln in T.wilcoxon_table(results).splitlines() if "VLAAD-MIL > w/o" in ln)
    assert line.startswith(f"| VLAAD-MIL > w/o VLAAD | {t['n']} ({t['n_nonzero']}) | ")
    assert f"[{t['ci95'][0]:+.2f}, {t['ci95'][1]:+.2f}]" in line and line.endswith("| exact |")
    # Route 0: every row drove the whole route without infraction -> a tie, and it is said.
    assert "tie on 1 of 6 routes" in T.ties_line(results) and "`merge/v3@0`" in T.ties_line(results)


def test_publish_drops_traces_keeps_the_schema_and_refuses_a_hand_edited_summary(tmp_path):
    results = fake_results()
    path = P.write_published(results, tmp_path)
    assert path.name == "sb3-unit.json"
    data = json.loads(path.read_text())
    R.validate_results(data)
    dropped = set(P.DROPPED_RECORD_KEYS)
    assert all(not dropped & set(rec) for recs in data["rows"].values() for rec in recs)
    for t in data["wilcoxon"]:
        assert {"a", "b", "n", "n_nonzero", "W", "p", "method", "mean_diff", "ci95"} <= set(t)
    assert data["ties"]["routes"] == ["merge/v3@0"]
    assert T.readme_tables(data) == T.readme_tables(results)
    edited = json.loads(json.dumps(results))
    edited["summary"]["baseline"]["ds"] += 1.0
    with pytest.raises(ValueError, match="disagrees"):
        P.publish(edited)


def test_report_command_writes_the_published_file_and_prints_the_tables(tmp_path, capsys):
    results = fake_results()
    run_dir = tmp_path / "run"
    R.write_results_json(results, run_dir / "results.json")
    out = tmp_path / "docs" / "results"
    assert main(["report", str(run_dir), "--write", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed == T.readme_tables(results)
    assert main(["report", str(out / "sb3-unit.json")]) == 0
    assert capsys.readouterr().out == printed
    assert main(["report", str(tmp_path / "missing.json")]) == 2
    assert "no such results file" in capsys.readouterr().err


def test_report_command_pools_several_files_per_scenario(tmp_path, capsys):
    results = fake_results()
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    R.write_results_json(results, a)
    R.write_results_json(results, b)
    assert main(["report", str(a), "--scenarios"]) == 0
    one = capsys.readouterr().out
    assert one == T.readme_tables(results) + "\n" + T.scenario_table(results) + "\n"
    assert main(["report", str(a), str(b), "--scenarios"]) == 0
    assert capsys.readouterr().out == T.scenario_table(results, results) + "\n"
    # every rate recomputes from the doubled episodes: the same Col/km and DS per scenario
    assert T.scenario_table(results, results) == T.scenario_table(results)
    # ... and pooling really takes both files' episodes: a crash-free copy halves Col/km
    clean = json.loads(json.dumps(results))
    for recs in clean["rows"].values():
        for rec in recs:
            rec["infractions"] = []
    assert "| 0.0 / " in T.scenario_table(clean)
    assert T.scenario_table(results, clean) != T.scenario_table(results)
    assert main(["report", str(a), str(b)]) == 2  # several files: --scenarios only
    assert "--scenarios" in capsys.readouterr().err
    assert main(["report", str(a), str(b), "--scenarios", "--write", str(tmp_path / "w")]) == 2
    fewer = dict(results, rows={k: v for k, v in results["rows"].items() if k != "finetune_vlaad"})
    with pytest.raises(ValueError, match="same rows"):
        T.scenario_table(results, fewer)


def test_open_loop_line_names_the_split_and_its_collision_events():
    results = fake_results()
    assert T.open_loop_line(results) is None
    results["config"]["open_loop"] = {
        "vlaad_mil": {
            "auc": 0.7634,
            "split": "val",
            "split_counts": {"clips": 115, "collision_clips": 90, "collision_events": 15},
        },
        "vlaad": {"auc": 0.718, "split": "val"},
    }
    line = T.open_loop_line(results)
    assert line == (
        "Open loop: VLAAD-MIL AUC 0.763 (val split: 115 clips, 90 collision clips from 15 "
        "collision events); VLAAD AUC 0.718 (val split)."
    )
    assert T.readme_tables(results).endswith(line + "\n")


def test_warning_line_reads_the_diagnosis_warnings():
    results = fake_results()
    assert T.warning_line(results) is None  # a run without shield rows (or from before them)
    warn = {"auc": 0.3944, "ap": 0.148, "ticks": 3605, "positives": 644, "episodes": 20}
    results["config"]["diagnosis"] = {
        "shield_calibration": {"horizon_s": 3.0, "token": {"warning": warn}},
        "shield": {"baseline_shield": {"warning": {**warn, "auc": 0.5382, "ap": None}}},
    }
    line = T.warning_line(results)
    assert line == (
        "Closed-loop warning (per-tick AUC of the shield's risk against a collision within 3 s; "
        "0.5 is chance): VLAAD-MIL token 0.394 on the calibration episodes (644 of 3605 ticks "
        "positive, AP 0.148), 0.538 on the evaluation episodes (644 of 3605 ticks positive, "
        "AP n/a)."
    )
    warn.update(auc_tick_matched=0.5234, auc_clock=0.7369)  # recorded by newer runs
    assert T.warning_line(results).startswith(
        "Closed-loop warning (per-tick AUC of the shield's risk against a collision within 3 s; "
        "0.5 is chance): VLAAD-MIL token 0.394 on the calibration episodes (644 of 3605 ticks "
        "positive, AP 0.148; same-tick pairs 0.523, the episode clock alone 0.737), 0.538"
    )


def test_onset_line_gives_the_quartiles_of_the_first_contacts():
    results = fake_results()
    results["config"]["rollout"] = {"control_hz": 10}
    base = results["rows"]["baseline"]
    assert T.onset_line(results, "no_such_row") is None
    ticks = [10, 20, 30, 40, None, 55] + [None] * (len(base) - 6)
    for rec, tick in zip(base, ticks, strict=True):
        rec["infractions"] = [] if tick is None else [{"type": "vehicle", "tick": tick}]
    first = [rec for rec in base if rec["infractions"]]
    expected = np.quantile([r["infractions"][0]["tick"] / 10 for r in first], [0.25, 0.5, 0.75])
    line = T.onset_line(results)
    assert line == (
        f"First contacts (baseline row): {len(first)} of {len(base)} episodes, at "
        + " / ".join(f"{q:.1f}" for q in expected)
        + " s after the start (quartiles)."
    )
    for rec in base:
        rec["infractions"] = [{"type": "stuck", "tick": 5}]  # not a contact
    assert T.onset_line(results) is None


def test_write_probe_records_the_command_and_writes_nothing_without_a_path(tmp_path):
    out = tmp_path / "probe.json"
    P.write_probe(out, "vlaad-x", "benchmarks/x.py", ["RUN", "--row", "r"], {"rows": {"a": 1}})
    assert json.loads(out.read_text()) == {
        "format": "vlaad-x",
        "probe": "python benchmarks/x.py RUN --row r",
        "rows": {"a": 1},
    }
    P.write_probe(None, "vlaad-x", "benchmarks/x.py", [], {"rows": {}})  # no --out: nothing
    assert [p.name for p in tmp_path.iterdir()] == ["probe.json"]
