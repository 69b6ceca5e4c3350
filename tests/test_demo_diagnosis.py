"""`vlaad demo` with the diagnosis rows on (smoke preset, every stack): the oracle, placebo and
shield rows are trained / calibrated / evaluated, and the paper's four rows stay golden."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from benchmark_scripts import benchmark
from golden.regenerate import golden_rows, mismatch

from vlaad_plugin import pipeline
from vlaad_plugin.closedloop import report as R
from vlaad_plugin.closedloop import tables
from vlaad_plugin.recipes.diagnosis import DIAGNOSIS_ROWS

GOLDEN = Path(__file__).resolve().parent / "golden"


@pytest.fixture(scope="module")
def tfpp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnosis") / "tfpp"
    preset = pipeline.PRESETS["smoke"].replace(rows=["all"])
    pipeline.run_pipeline(preset, out, progress=False, log=[].append)
    return out


def _check_run(out: Path, policy: str) -> dict:
    results = json.loads((out / "results.json").read_text())
    R.validate_results(results)
    assert list(results["rows"]) == [*R.ROWS, *DIAGNOSIS_ROWS]
    golden = json.loads((GOLDEN / f"smoke-{policy}.json").read_text())["rows"]
    got = json.loads(json.dumps(golden_rows(results), sort_keys=True))
    for row in R.ROWS:  # the paper's rows are untouched by the diagnosis rows
        diff = mismatch(got[row], golden[row], row)
        assert diff is None, f"{policy}: differs from golden at {diff}"
    diag = results["config"]["diagnosis"]
    stages = json.loads((out / "stages.json").read_text())
    token_steps = stages["finetune"]["info"]["finetune_vlaad_mil"]["steps"]
    for row in ("finetune_oracle", "finetune_placebo"):
        assert diag["finetune"][row]["steps"] == token_steps  # trained exactly as the token rows
        assert diag["finetune"][row]["epochs"] == 5
    cal = diag["shield_calibration"]
    assert all(r.split("@")[0] in results["config"]["train_configs"] for r in cal["routes"])
    assert cal["config"] == {
        "shield_rule": "budget",  # the default: the most recall within 10 % interventions
        "shield_budget": 0.1,
        "shield_min_hold_ticks": 10,
        "shield_action": "brake",  # the default: brake, the agent's steering kept
        "shield_oracle": "constant_velocity",  # the default: every published oracle row
    }
    for source in ("token", "oracle"):
        assert 0.0 < cal[source]["used"] <= 1.0 and cal[source]["rule"] == "budget"
        if not cal[source]["fallback"]:  # the replayed calibration fits the budget
            assert cal[source]["rate"] <= 0.1
            assert cal[source]["replay"]["intervention_rate"] == cal[source]["rate"]
    assert (out / "eval" / "calibration_records.json").is_file()
    drawn = diag["shield_episode"]
    if "path" in drawn:  # an episode where a shield avoided the baseline's collision
        assert (out / "plots" / "shield_episode_frames.png").stat().st_size > 0
        assert drawn["replay_matches"] == {"baseline": True, drawn["row"]: True}
    for row in ("baseline_shield", "baseline_oracle_shield"):
        summary = diag["shield"][row]
        assert 0.0 <= summary["intervention_rate"] <= 1.0
        for rec in results["rows"][row]:
            assert rec["shield"]["ticks"] == rec["ticks"]
        # the watched risk's warning on the row's own episodes: every tick, every episode
        assert summary["warning"]["ticks"] == sum(r["ticks"] for r in results["rows"][row])
        assert summary["warning"]["episodes"] == len(results["rows"][row])
    for source in ("token", "oracle"):
        assert cal[source]["warning"]["episodes"] == len(cal["routes"])
    placebo = results["rows"]["finetune_placebo"]
    assert all(len(rec["risk"]) == rec["ticks"] for rec in placebo)
    assert (out / "plots" / "rows_ci.png").stat().st_size > 0
    md = (out / "results.md").read_text()
    assert tables.shield_table(results) in md and "pretrained + shield (oracle)" in md
    assert tables.warning_line(results) in md
    pairs = {(t["a"], t["b"]) for t in results["wilcoxon"]}
    assert {("finetune_oracle", "finetune_no_token"), ("baseline_shield", "baseline")} <= pairs
    return results


def test_tfpp_diagnosis_rows(tfpp_run):
    _check_run(tfpp_run, "tfpp")


@pytest.mark.parametrize("policy", ["sb3", "lerobot"])
def test_other_stacks_diagnosis_rows(tfpp_run, tmp_path, policy):
    out = tmp_path / policy
    shutil.copytree(tfpp_run, out)
    preset = pipeline.PRESETS["smoke"].replace(rows=["all"])
    pipeline.run_pipeline(preset, out, progress=False, log=[].append, redo="demos", policy=policy)
    _check_run(out, policy)


def test_rows_switch_reruns_only_the_diagnosis(tfpp_run, tmp_path):
    out = tmp_path / "switch"
    shutil.copytree(tfpp_run, out)
    lines: list[str] = []
    preset = pipeline.PRESETS["smoke"].replace(rows=["baseline_oracle_shield"])
    pipeline.run_pipeline(preset, out, progress=False, log=lines.append)
    assert any("[evaluate] cached" in line for line in lines)
    assert any("[diagnosis] running" in line for line in lines)
    results = json.loads((out / "results.json").read_text())
    assert list(results["rows"]) == [*R.ROWS, "baseline_oracle_shield"]


def test_rundir_fields_added_since_count_as_their_defaults(tmp_path):
    from vlaad_plugin.pipeline.rundir import RunDir

    smoke = pipeline.PRESETS["smoke"]
    stored = json.loads(json.dumps(smoke.to_dict()))
    for key in ("rows", "risk_lr_scale", "risk_input"):  # a run dir written before they existed
        stored.pop(key)
    state = {"_preset": stored, **{s: {"seconds": 1.0, "info": {}} for s in pipeline.STAGES}}
    (tmp_path / "stages.json").write_text(json.dumps(state))
    run = RunDir(tmp_path, smoke, pipeline.STAGES, None, [].append)
    assert all(run.done(s) for s in pipeline.STAGES)
    lines: list[str] = []
    run = RunDir(tmp_path, smoke.replace(rows=["all"]), pipeline.STAGES, None, lines.append)
    assert [s for s in pipeline.STAGES if not run.done(s)] == ["diagnosis", "report"]
    with pytest.raises(ValueError, match="another preset"):
        RunDir(tmp_path, smoke.replace(risk_input="logit"), pipeline.STAGES, None, [].append)


def test_the_saved_episode_is_replayed_with_frames_for_both_twins(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import numpy as np

    from vlaad_plugin.closedloop.rollout import RolloutConfig
    from vlaad_plugin.pipeline import diagnosis as D

    def rec(route, crash_tick=None, risk=None, intervals=()):
        out = {
            "route": route,
            "seed": 0,
            "km": 0.1,
            "ticks": 40,
            "outcome": "collision" if crash_tick else "timeout",
            "infractions": [{"type": "vehicle", "tick": crash_tick}] if crash_tick else [],
        }
        if risk is not None:
            out["risk"] = risk
            out["shield"] = {"ticks": 40, "intervals": [list(i) for i in intervals]}
        return out

    baseline = [rec("a", crash_tick=30), rec("b", crash_tick=20)]
    shielded = [
        rec("a", crash_tick=35, risk=[0.1] * 40),
        rec("b", risk=[0.9] * 40, intervals=[(5, 40)]),
    ]
    replays = {"baseline": {"b": baseline[1]}, "shield": {"b": shielded[1]}}
    calls = []

    def fake_run_episode(agent, route, seed, cfg):
        calls.append((agent, route.name, seed, cfg.record_frames))
        want = replays[agent][route.name]
        return {**want, "frames": np.zeros((8, 16, 16, 3), np.uint8)}

    factory = lambda name: SimpleNamespace(build=lambda: name)  # noqa: E731
    monkeypatch.setattr(D, "run_episode", fake_run_episode)
    ev = SimpleNamespace(
        routes=[SimpleNamespace(name="a"), SimpleNamespace(name="b")],
        rollout=RolloutConfig(),
        factories={"baseline": factory("baseline")},
    )
    path = tmp_path / "frames.png"
    info = D.replay_shield_episode(
        ev,
        {"baseline_shield": factory("shield")},
        {"baseline": baseline},
        {"baseline_shield": shielded},
        path,
        {"baseline_shield": 0.5},
    )
    # route a's shield did not avoid the crash; b's did, overriding before it
    assert info["row"] == "baseline_shield" and info["route"] == "b" and info["seed"] == 0
    assert info["replay_matches"] == {"baseline": True, "baseline_shield": True}
    assert [c[1:] for c in calls] == [("b", 0, True), ("b", 0, True)]
    assert path.stat().st_size > 0
    none = D.replay_shield_episode(ev, {}, {"baseline": baseline}, {}, tmp_path / "none.png")
    assert "note" in none and not (tmp_path / "none.png").exists()


def test_the_shield_episode_is_redrawn_from_a_run_directory(tfpp_run, tmp_path):
    from vlaad_plugin.pipeline.diagnosis import redraw_shield_episode

    out = tmp_path / "redraw"
    shutil.copytree(tfpp_run, out)
    assert "note" in redraw_shield_episode(out)  # no smoke episode had its collision avoided
    results = json.loads((out / "results.json").read_text())
    twin = results["rows"]["baseline"][0]  # pretend the baseline collided, the shield did not
    twin["infractions"] = [{"type": "vehicle", "tick": twin["ticks"]}]
    twin["outcome"] = "collision"
    shielded = next(
        r for r in results["rows"]["baseline_oracle_shield"] if r["route"] == twin["route"]
    )
    shielded["infractions"] = []
    (out / "results.json").write_text(json.dumps(results))
    drawn = redraw_shield_episode(out, tmp_path / "episode.png")
    assert drawn["row"] in ("baseline_shield", "baseline_oracle_shield")
    assert drawn["route"] == twin["route"] and (tmp_path / "episode.png").stat().st_size > 0
    assert set(drawn["replay_matches"]) == {"baseline", drawn["row"]}


def test_shield_rule_flags_reach_the_preset_and_are_validated():
    import argparse

    from vlaad_plugin.pipeline import cli as demo_cli
    from vlaad_plugin.pipeline.presets import DIAGNOSIS_FIELDS, PRESETS

    parser = argparse.ArgumentParser()
    demo_cli.add_arguments(parser)
    args = parser.parse_args(
        ["--shield-rule", "youden", "--shield-budget", "0.05", "--shield-action", "recover"]
    )
    assert (args.shield_rule, args.shield_budget, args.shield_action) == ("youden", 0.05, "recover")
    preset = PRESETS["quick"]
    assert (preset.shield_rule, preset.shield_budget, preset.shield_action) == (
        "budget",
        0.10,
        "brake",
    )
    # re-runs diagnosis only
    assert {"shield_rule", "shield_budget", "shield_action"} <= set(DIAGNOSIS_FIELDS)
    with pytest.raises(ValueError, match="shield_action"):
        preset.replace(shield_action="swerve")
    from vlaad_plugin.pipeline.diagnosis import DiagnosisConfig

    with pytest.raises(ValueError, match="shield_action"):
        DiagnosisConfig(shield_action="swerve")
    with pytest.raises(ValueError, match="shield_rule"):
        preset.replace(shield_rule="median")
    with pytest.raises(ValueError, match="shield_budget"):
        preset.replace(shield_budget=1.5)


def test_shield_hold_flag_reaches_the_rows_in_ticks(monkeypatch, tmp_path):
    import argparse

    from vlaad_plugin.pipeline import cli as demo_cli
    from vlaad_plugin.pipeline.presets import DIAGNOSIS_FIELDS, PRESETS

    parser = argparse.ArgumentParser()
    demo_cli.add_arguments(parser)
    assert parser.parse_args([]).shield_hold is None
    assert parser.parse_args(["--shield-hold", "0.1"]).shield_hold == 0.1
    assert PRESETS["quick"].shield_hold_s == 0.5
    assert "shield_hold_s" in DIAGNOSIS_FIELDS  # a new hold re-runs the diagnosis stage only
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="shield_hold_s"):
            PRESETS["quick"].replace(shield_hold_s=bad)

    seen = {}

    def fake_pipeline(preset, out, **kwargs):
        seen["preset"] = preset
        raise ValueError("stop here")

    monkeypatch.setattr(demo_cli, "run_pipeline", fake_pipeline)
    args = parser.parse_args(["--preset", "smoke", "--out", str(tmp_path), "--shield-hold", "0.1"])
    assert demo_cli.run(args) == 2
    assert seen["preset"].shield_hold_s == 0.1
    # the run turns seconds into control ticks, at least one
    from vlaad_plugin.pipeline.diagnosis import DiagnosisConfig

    for hold, hz, ticks in ((0.5, 20, 10), (0.1, 20, 2), (0.01, 20, 1), (0.25, 4, 1)):
        config = DiagnosisConfig.from_preset(PRESETS["quick"].replace(shield_hold_s=hold), hz)
        assert config.shield_min_hold_ticks == ticks
        assert config.shield(0.3).min_hold_ticks == ticks
    assert DiagnosisConfig.from_preset(PRESETS["quick"], 20) == DiagnosisConfig()


def test_closedloop_warning_benchmark_splits_the_runs_warnings(tfpp_run, tmp_path, capsys):
    bench = benchmark("closedloop_warning")
    assert bench.main([str(tfpp_run), "--out", str(tmp_path / "w.json")]) == 0
    written = json.loads((tmp_path / "w.json").read_text())["runs"][tfpp_run.name]
    results = json.loads((tfpp_run / "results.json").read_text())
    diag = results["config"]["diagnosis"]
    sources = written["sources"]
    # the "all ticks" split is what the diagnosis stage recorded
    assert (
        sources["token, calibration"]["all ticks"] == diag["shield_calibration"]["token"]["warning"]
    )
    assert (
        sources["oracle, evaluation"]["all ticks"]
        == diag["shield"]["baseline_oracle_shield"]["warning"]
    )
    for splits in sources.values():
        assert splits["full window"]["ticks"] <= splits["all ticks"]["ticks"]
    assert "| tfpp | token, evaluation |" in capsys.readouterr().out


def test_shield_timing_probe_replays_the_row_and_moves_only_its_times(tfpp_run, tmp_path):
    from vlaad_plugin.closedloop.shield_metrics import shield_episode

    def engaged(rec):
        return {t for a, b in shield_episode(rec)["intervals"] for t in range(a, b)}

    bench = benchmark("probe_shield_timing")
    row = "baseline_oracle_shield"
    shielded = json.loads((tfpp_run / "eval" / "diagnosis_records.json").read_text())[row]
    kept = bench.probe(tfpp_run, row, keep_times=True, workers=1, progress=False)
    # the row's own engagement times, replayed: the row's episodes, exactly
    assert kept["episodes_equal_to_row"] == len(shielded)
    assert [engaged(r) for r in kept["placebo_records"]] == [engaged(r) for r in shielded]
    assert {t["alternative"] for t in kept["wilcoxon"]} == {
        f"{row} > placebo",
        "placebo > baseline",
        f"{row} > baseline",
    }
    # a copy whose row engaged on ticks 1, 2 and 5 of every episode (the smoke shield may never
    # engage): the replay engages on those ticks, the shuffle on as many, elsewhere
    run = tmp_path / "run"
    shutil.copytree(tfpp_run, run)
    path = run / "eval" / "diagnosis_records.json"
    records = json.loads(path.read_text())
    for rec in records[row]:
        rec["shield"] = {**rec["shield"], "intervals": [[1, 3], [5, 6]], "interventions": 3}
        assert rec["shield"]["ticks"] >= 6
    path.write_text(json.dumps(records))
    planned = {1, 2, 5}
    kept = bench.probe(run, row, keep_times=True, workers=1, progress=False)
    for rec in kept["placebo_records"]:
        assert engaged(rec) == {t for t in planned if t < rec["ticks"]}
    moved = bench.probe(run, row, keep_times=False, workers=1, progress=False)
    for rec in moved["placebo_records"]:
        assert len(engaged(rec)) <= 3  # as many overrides, fewer if the episode ends sooner
    assert any(engaged(r) != planned for r in moved["placebo_records"])


def test_fresh_routes_probe_reproduces_the_run_on_its_own_routes(tfpp_run):
    from vlaad_plugin.closedloop.metrics import aggregate
    from vlaad_plugin.closedloop.routes import ROUTE_SEED_BASE

    bench = benchmark("probe_fresh_routes")
    results = json.loads((tfpp_run / "results.json").read_text())
    rows = ["baseline_oracle_shield", "baseline_shield"]
    same = bench.probe(tfpp_run, ROUTE_SEED_BASE, rows, workers=1, progress=False)
    # the run's own route seeds: its routes, and its baseline and shield rows episode for episode
    assert same["routes"] == results["routes"]
    for name in ["baseline", *rows]:
        assert same["rows"][name] == json.loads(json.dumps(aggregate(results["rows"][name])))
    cal = results["config"]["diagnosis"]["shield_calibration"]
    assert same["thresholds"] == {
        "baseline_oracle_shield": cal["oracle"]["used"],
        "baseline_shield": cal["token"]["used"],
    }
    # the run's results file read as that probe (--table of a demo's results): the same figures
    own = json.loads(json.dumps(bench.own_routes(results)))
    for key in ("rows", "thresholds", "interventions", "routes", "seeds", "oracle"):
        assert own[key] == json.loads(json.dumps(same[key])), key
    by_row = sorted(json.loads(json.dumps(same["wilcoxon"])), key=lambda t: t["a"])
    assert sorted(own["wilcoxon"], key=lambda t: t["a"]) == by_row
    fresh = bench.probe(tfpp_run, 9_800_000, rows[:1], workers=1, progress=False)
    assert fresh["routes"] != results["routes"] and set(fresh["rows"]) == {"baseline", rows[0]}
    with pytest.raises(SystemExit, match="no shield row"):
        bench.probe(tfpp_run, 9_800_000, ["finetune_oracle"], workers=1, progress=False)
    # --pool: another pipeline seed's probe of the same fresh routes, its shield 1 DS better
    found = json.loads(json.dumps(fresh))
    other = json.loads(json.dumps(fresh))
    other["pipeline_seed"] = fresh["pipeline_seed"] + 1
    other["thresholds"][rows[0]] += 0.01  # its own calibration
    for r in other["records"][rows[0]]:
        r["driving_score"] += 1.0
    ((label, both),) = bench.pooled_labelled([("TF++", found), ("TF++", other)])
    one, two = fresh["interventions"][rows[0]], both["interventions"][rows[0]]
    assert label == "TF++" and both["thresholds"] == {rows[0]: None}
    assert (two["ticks"], two["interventions"]) == (2 * one["ticks"], 2 * one["interventions"])
    test, alone = both["wilcoxon"][0], fresh["wilcoxon"][0]
    assert test["n"] == 2 * len(fresh["routes"])  # (pipeline seed, route) pairs
    assert test["mean_diff"] == pytest.approx(alone["mean_diff"] + 0.5)
    pooled = bench.pooled_table([("TF++", found), ("TF++", other)])
    assert "| TF++ | oracle (brake) | per seed |" in pooled
    with pytest.raises(ValueError, match="one probe per pipeline seed"):
        bench.pool([found, found])
    shared = dict(other, thresholds=found["thresholds"])  # the same thresholds (sweeps): kept
    assert bench.pool([found, shared])["thresholds"] == found["thresholds"]
    # --sweep: the calibrated threshold among others is the row itself, episode for episode
    oracle = cal["oracle"]["used"]
    swept = bench.probe(
        tfpp_run, ROUTE_SEED_BASE, rows[:1], workers=1, progress=False, sweep=[oracle, 1.0]
    )
    names = [f"baseline_oracle_shield@{oracle:g}", "baseline_oracle_shield@1"]
    assert swept["thresholds"] == dict(zip(names, [oracle, 1.0], strict=True))
    assert set(swept["rows"]) == {"baseline", *names}
    assert swept["rows"][names[0]] == same["rows"]["baseline_oracle_shield"]
    assert [t["a"] for t in swept["wilcoxon"]] == names
    assert f"| TF++ | oracle (brake) | {oracle:.3f} |" in bench.table([("TF++", swept)])
    # --scenarios: the sweep's episodes per scenario, its shield rows labelled with their threshold
    per = bench.scenario_tables([("TF++", swept), ("TF++", swept)])
    assert per.startswith("TF++:\n\n| row |")
    assert per.endswith(
        tables.scenario_table({"rows": swept["records"]}, {"rows": swept["records"]})
    )
    assert f"| pretrained + shield (oracle) at {oracle:g} |" in per
    with pytest.raises(ValueError, match="threshold"):
        bench.probe(tfpp_run, ROUTE_SEED_BASE, rows[:1], workers=1, progress=False, sweep=[1.5])
    # --oracle: the oracle shield on another oracle model, at swept thresholds only
    lookahead = (("model", "lookahead"), ("period_ticks", 5))
    with pytest.raises(ValueError, match="--sweep"):
        bench.probe(
            tfpp_run, ROUTE_SEED_BASE, rows[:1], workers=1, progress=False, oracle=lookahead
        )
    ahead = bench.probe(
        tfpp_run,
        ROUTE_SEED_BASE,
        rows[:1],
        workers=1,
        progress=False,
        sweep=[1.0],
        oracle=lookahead,
    )
    assert ahead["oracle"] == {"model": "lookahead", "period_ticks": 5}
    assert ahead["rows"]["baseline"] == same["rows"]["baseline"]
    assert "| TF++ | oracle, lookahead (brake) | 1.000 |" in bench.table([("TF++", ahead)])
    with pytest.raises(ValueError, match="oracle differs"):
        bench.pool([found, dict(other, oracle=dict(lookahead))])
    # --hold / --action: the brake filter of every tick's proposal, its own hold and safe action
    brake = (("model", "brake"), ("horizon_s", 6.0), ("proposal", True))
    for changed in ({"hold_ticks": 1}, {"action": "expert"}):
        with pytest.raises(ValueError, match="--sweep"):
            bench.probe(tfpp_run, ROUTE_SEED_BASE, rows[:1], workers=1, progress=False, **changed)
    filtered = bench.probe(
        tfpp_run,
        ROUTE_SEED_BASE,
        rows[:1],
        workers=1,
        progress=False,
        sweep=[0.01],
        oracle=brake,
        hold_ticks=1,
        action="expert",
    )
    assert (filtered["min_hold_ticks"], filtered["safe_action"]) == (1, "expert")
    assert filtered["rows"]["baseline"] == same["rows"]["baseline"]
    assert "| TF++ | oracle, brake (expert) | 0.010 |" in bench.table([("TF++", filtered)])
    # --policy: the fine-tune without the token drives instead; alone it is the run's own row
    with pytest.raises(ValueError, match="--sweep"):
        bench.probe(tfpp_run, ROUTE_SEED_BASE, rows[:1], 1, False, policy="finetune_no_token")
    with pytest.raises(ValueError, match="--policy"):
        bench.probe(tfpp_run, ROUTE_SEED_BASE, rows[:1], 1, False, [1.0], policy="finetune_vlaad")
    tuned = bench.probe(
        tfpp_run, ROUTE_SEED_BASE, rows[:1], 1, False, [0.01], brake, 1, "expert",
        policy="finetune_no_token",
    )  # fmt: skip
    assert tuned["policy"] == "finetune_no_token" and filtered["policy"] == "pretrained"
    own_row = json.loads(json.dumps(aggregate(results["rows"]["finetune_no_token"])))
    assert tuned["rows"]["baseline"] == own_row
    assert "\n| fine-tuned 5 ep, w/o VLAAD (baseline) |" in bench.scenario_tables([("T", tuned)])
    with pytest.raises(ValueError, match="different policies"):
        bench.scenario_tables([("T", tuned), ("T", filtered)])


def test_warmup_probe_reproduces_the_calibration_without_a_warmup(tfpp_run, tmp_path):
    bench = benchmark("probe_warmup_warning")
    found = bench.probe(tfpp_run, [0.0, 1.0], workers=1, progress=False)
    cal = json.loads((tfpp_run / "results.json").read_text())["config"]["diagnosis"][
        "shield_calibration"
    ]
    for source in ("token", "oracle"):  # no warm-up: the calibration episodes, exactly
        assert found["warmups"]["0"]["calibration"][source] == cal[source]["warning"]
    one = found["warmups"]["1"]
    assert one["ticks"] == 20
    assert found["scorer"] == str((tfpp_run / "scorers" / "vlaad_mil").resolve())
    assert (
        one["calibration"]["token"]["ticks"]
        <= found["warmups"]["0"]["calibration"]["token"]["ticks"]
    )


def test_warmup_probe_takes_another_scorer_and_fresh_routes(tfpp_run):
    bench = benchmark("probe_warmup_warning")
    vlaad = str((tfpp_run / "scorers" / "vlaad").resolve())
    mil = str((tfpp_run / "scorers" / "vlaad_mil").resolve())
    found = bench.probe(
        tfpp_run,
        [0.0],
        workers=1,
        progress=False,
        scorer=vlaad,
        fresh_seed_base=9_700_000,
        compare=[("mil", mil)],
    )
    entry = found["warmups"]["0"]
    assert found["scorer"] == vlaad and found["fresh_seed_base"] == 9_700_000
    assert set(entry) == {"ticks", "calibration", "evaluation", "fresh"}
    cal = json.loads((tfpp_run / "results.json").read_text())["config"]["diagnosis"][
        "shield_calibration"
    ]
    # the same calibration episodes (the policy drives, the scorer only watches)
    assert entry["calibration"]["oracle"] == cal["oracle"]["warning"]
    assert entry["calibration"]["token"]["ticks"] == cal["token"]["warning"]["ticks"]
    assert entry["calibration"]["mil"] == cal["token"]["warning"]  # the run's token, traced beside
    assert entry["fresh"]["token"]["ticks"] > 0 and found["compare"] == {"mil": mil}


def test_pipeline_seeds_pool_routes_of_each_run_as_their_own_pairs(tfpp_run, tmp_path, capsys):
    bench = benchmark("summarize_pipeline_seeds")
    results = json.loads((tfpp_run / "results.json").read_text())
    other = json.loads(json.dumps(results))
    other["config"]["seed"] = results["config"]["seed"] + 1
    for records in other["rows"].values():  # a different run: every DS shifted by its row
        for r in records:
            r["driving_score"] = float(r["driving_score"]) + 1.0
    other["rows"]["finetune_vlaad_mil"] = [
        {**r, "driving_score": r["driving_score"] + 2.0}
        for r in other["rows"]["finetune_vlaad_mil"]
    ]
    other["rows"].pop("baseline_shield")  # a row one run lacks is left out of the pool
    second = tmp_path / "other.json"
    second.write_text(json.dumps(other))
    out = tmp_path / "pooled.json"
    assert bench.main([str(tfpp_run), str(second), "--what", "test", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    pooled = doc["pooled"]
    assert pooled["rows_left_out"] == ["baseline_shield"]
    n_routes = len(results["routes"])
    tests = {t["alternative"]: t for t in pooled["wilcoxon"]}
    first = {t["alternative"]: t for t in doc["runs"][0]["wilcoxon"]}
    test = tests["finetune_vlaad_mil > finetune_no_token"]
    assert test["n"] == 2 * n_routes  # (pipeline seed, route) pairs, never averaged across runs
    # the second run's differences are the first's + 2: the pooled mean is their average
    assert test["mean_diff"] == pytest.approx(first[test["alternative"]]["mean_diff"] + 1.0)
    ds = {k: v["ds"] for k, v in pooled["rows"].items()}
    assert ds["baseline"] == pytest.approx(
        (doc["runs"][0]["rows"]["baseline"]["ds"] + doc["runs"][1]["rows"]["baseline"]["ds"]) / 2
    )
    # the shield both runs have: its overrides over the pooled ticks, each run's threshold kept
    shield = [run["shields"]["baseline_oracle_shield"] for run in doc["runs"]]
    together = pooled["shields"]["baseline_oracle_shield"]
    assert list(pooled["shields"]) == ["baseline_oracle_shield"]
    assert shield[0] == shield[1]  # the second run's episodes are the first's, rescored
    assert together["ticks"] == 2 * shield[0]["ticks"]
    assert together["interventions"] == 2 * shield[0]["interventions"]
    assert together["threshold"] is None  # each run calibrated its own
    assert together["intervention_rate"] == pytest.approx(shield[0]["intervention_rate"])
    printed = capsys.readouterr().out
    assert "| VLAAD-MIL > w/o VLAAD |" in printed
    assert f"| pretrained + shield (oracle) | {shield[0]['threshold']:.3f}, " in printed
    # the same pipeline seed twice, or other routes, are refused with the reason
    with pytest.raises(SystemExit):
        bench.main([str(tfpp_run), str(tfpp_run / "results.json"), "--what", "t"])
    assert "one run per pipeline seed" in capsys.readouterr().err
    other["routes"] = other["routes"][1:]
    second.write_text(json.dumps(other))
    with pytest.raises(SystemExit):
        bench.main([str(tfpp_run), str(second), "--what", "t"])
    assert "evaluation routes differ" in capsys.readouterr().err
