"""The ``"driven"`` shield-threshold rule (a ladder from the replayed threshold, driven in closed
loop on the calibration routes) and the paired / unjudged intervention counts."""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin import pipeline
from vlaad_plugin.closedloop.shield_metrics import (
    DRIVEN_LADDER_SIZE,
    THRESHOLD_RULES,
    budget_threshold,
    calibrate_thresholds,
    driven_ladder,
    driven_threshold,
    intervention_summary,
)
from vlaad_plugin.pipeline import cli as demo_cli
from vlaad_plugin.pipeline import diagnosis as D
from vlaad_plugin.sim.oracle import BRAKE_HORIZON_S


def _log(ticks, intervals):
    n = sum(b - a for a, b in intervals)
    return {
        "ticks": ticks,
        "interventions": n,
        "engagements": len(intervals),
        "intervals": intervals,
    }


def _record(route, ticks, crash_tick=None, log=None, risk=None):
    rec = {"route": route, "seed": 0, "ticks": ticks, "infractions": []}
    rec["outcome"] = "collision" if crash_tick is not None else "timeout"
    if crash_tick is not None:
        rec["infractions"] = [{"type": "vehicle", "tick": crash_tick}]
    if log is not None:
        rec["shield"] = log
    if risk is not None:
        rec["risk"] = risk
    return rec


# -- selection: the first driven candidate within the budget ----------------------------------


def test_driven_threshold_takes_the_first_candidate_that_fits():
    ladder = [
        {"threshold": 0.2, "rate": 0.31},
        {"threshold": 0.3, "rate": 0.18},
        {"threshold": 0.4, "rate": 0.09},
        {"threshold": 0.6, "rate": 0.04},
    ]
    pick = driven_threshold(ladder, 0.10)
    assert pick == {"threshold": 0.4, "rate": 0.09, "index": 2, "within_budget": True}
    assert driven_threshold(ladder, 0.18)["index"] == 1  # <= the budget fits
    assert driven_threshold(ladder, 0.5)["index"] == 0
    # none fits: the last candidate, not within the budget
    none = driven_threshold(ladder, 0.01)
    assert none == {"threshold": 0.6, "rate": 0.04, "index": 3, "within_budget": False}
    # non-monotone rates: still the first that fits, not the best
    bumpy = [{"threshold": 0.2, "rate": 0.3}, {"threshold": 0.3, "rate": 0.05}]
    assert driven_threshold([*bumpy, {"threshold": 0.5, "rate": 0.0}], 0.1)["threshold"] == 0.3
    empty = driven_threshold([], 0.1)
    assert empty["threshold"] is None and not empty["within_budget"]
    with pytest.raises(ValueError, match="strictly increasing"):
        driven_threshold([{"threshold": 0.3, "rate": 0.2}, {"threshold": 0.3, "rate": 0.1}], 0.1)


# -- the ladder: the replayed threshold, then the calibration risk quantiles -------------------


def test_ladder_by_hand():
    risks = [np.arange(50) / 100, np.arange(50, 100) / 100]  # 0.00 .. 0.99, two episodes
    # quantiles ("higher") at 0.95, 0.975, 0.9875, 0.99375 of 100 values: 0.95, 0.97, 0.98, 0.99;
    # the later levels repeat 0.99
    assert driven_ladder(risks, 0.5, 0.1) == pytest.approx([0.5, 0.95, 0.97, 0.98, 0.99])
    assert driven_ladder(risks, 0.5, 0.1, size=3) == pytest.approx([0.5, 0.95, 0.97])
    assert driven_ladder(risks, 0.96, 0.1) == pytest.approx([0.96, 0.97, 0.98, 0.99])  # > start
    assert driven_ladder(risks, None, 0.1) == []
    assert driven_ladder([np.zeros(5)], 0.2, 0.1) == [0.2]  # nothing above the start
    with pytest.raises(ValueError, match="budget"):
        driven_ladder(risks, 0.5, 1.5)


@settings(max_examples=60, deadline=None)
@given(
    traces=st.lists(st.lists(st.floats(0, 1), min_size=1, max_size=30), min_size=1, max_size=4),
    budget=st.floats(0.0, 1.0),
)
def test_ladder_starts_at_the_replayed_threshold_and_strictly_increases(traces, budget):
    start = budget_threshold(traces, budget, min_hold_ticks=2)["threshold"]
    ladder = driven_ladder(traces, start, budget)
    if start is None:
        assert ladder == []
        return
    assert ladder[0] == start and 1 <= len(ladder) <= DRIVEN_LADDER_SIZE
    assert all(b > a for a, b in zip(ladder, ladder[1:], strict=False))
    assert all(0.0 < t <= 1.0 for t in ladder)
    values = set(np.maximum(np.concatenate(traces), 1e-3).tolist())
    assert all(t in values for t in ladder[1:])  # the ticks' own values


def test_calibrate_thresholds_driven_rule():
    risk = [0.1] * 5 + [0.5] * 2 + [0.9] + [0.0] * 2
    records = [_record("a", 10, crash_tick=9, risk=risk), _record("b", 10, risk=[0.2] * 10)]
    kw = {"rule": "driven", "budget": 0.25, "min_hold_ticks": 2}
    budget = calibrate_thresholds(records, ["risk"], 3, **{**kw, "rule": "budget"})["risk"]
    undriven = calibrate_thresholds(records, ["risk"], 3, **kw)["risk"]
    assert undriven["rule"] == "driven" and undriven["driven"] is None
    assert undriven["replayed"] == {"threshold": budget["threshold"], "rate": budget["rate"]}
    assert undriven["threshold"] == budget["threshold"] == undriven["ladder"][0]
    ladder = undriven["ladder"]
    assert len(ladder) >= 2
    rows = [{"threshold": ladder[0], "rate": 0.4}, {"threshold": ladder[1], "rate": 0.2}]
    out = calibrate_thresholds(records, ["risk"], 3, driven={"risk": rows}, **kw)["risk"]
    assert out["threshold"] == ladder[1] and out["rate"] == 0.2 and out["within_budget"]
    assert out["driven"] == rows and out["replay"]["intervention_rate"] is not None
    over = [{"threshold": t, "rate": 0.5} for t in ladder]
    out = calibrate_thresholds(records, ["risk"], 3, driven={"risk": over}, **kw)["risk"]
    assert out["threshold"] == ladder[-1] and not out["within_budget"]
    with pytest.raises(ValueError, match="prefix of the ladder"):
        calibrate_thresholds(records, ["risk"], 3, driven={"risk": over[1:]}, **kw)


# -- the driving loop (diagnosis.drive_ladder), the simulator stood in for ---------------------


def test_drive_ladder_stops_each_source_at_its_first_fit(monkeypatch):
    routes = [SimpleNamespace(name="r0"), SimpleNamespace(name="r1")]
    twins = [_record("r0", 20), _record("r1", 20)]
    calls = []

    def fake_evaluate(factories, rts, seeds, rollout, *, executor, progress):
        assert list(rts) == routes and list(seeds) == [0]  # the calibration routes, seed 0
        calls.append({k: f.config.threshold for k, f in factories.items()})
        assert all(f.action == "recover" for f in factories.values())  # the config's safe action
        out = {}
        for kind, f in factories.items():
            # the driven shield overrides 20 - 20 * threshold of 20 ticks per episode
            n = int(round(20 - 20 * f.config.threshold))
            out[kind] = [_record(rt.name, 20, log=_log(20, [[0, n]] if n else [])) for rt in rts]
        return out

    monkeypatch.setattr(D, "evaluate", fake_evaluate)
    recipe = SimpleNamespace(agent_factory=lambda policy, scorer: SimpleNamespace())
    ctx = SimpleNamespace(policy_dirs={"baseline": "/p"}, scorer_dirs={"vlaad_mil": "/s"})
    rollout = SimpleNamespace(control_hz=20)
    ladders = {"oracle": [0.5, 0.8, 0.95, 0.99], "token": [0.9, 0.95]}
    config = D.DiagnosisConfig(shield_rule="driven", shield_budget=0.1, shield_action="recover")
    driven, episodes = D.drive_ladder(
        recipe, ctx, rollout, routes, twins, ladders, executor=None, progress=False, config=config
    )
    # rates: oracle 0.5, 0.2, 0.05 (fits: stop); token 0.1 (fits at once)
    assert calls == [{"oracle": 0.5, "token": 0.9}, {"oracle": 0.8}, {"oracle": 0.95}]
    assert [r["rate"] for r in driven["oracle"]] == pytest.approx([0.5, 0.2, 0.05])
    assert [r["threshold"] for r in driven["token"]] == [0.9]
    assert all(r["episodes"] == 2 and r["collisions"] == 0 for r in driven["oracle"])
    assert driven["oracle"][0]["paired_intervention_rate"] == pytest.approx(0.5)
    assert set(episodes) == {"oracle@0.5", "oracle@0.8", "oracle@0.95", "token@0.9"}
    assert driven_threshold(driven["oracle"], 0.1)["threshold"] == 0.95


# -- the flag ---------------------------------------------------------------------------------


def test_shield_rule_driven_parses_and_reaches_the_configs():
    assert "driven" in THRESHOLD_RULES
    parser = argparse.ArgumentParser()
    demo_cli.add_arguments(parser)
    assert parser.parse_args(["--shield-rule", "driven"]).shield_rule == "driven"
    preset = pipeline.PRESETS["quick"]
    assert preset.shield_rule == "budget"  # the default is unchanged
    assert preset.replace(shield_rule="driven").shield_rule == "driven"
    assert D.DiagnosisConfig(shield_rule="driven").shield_rule == "driven"
    assert D.DiagnosisConfig().shield_rule == "budget"


# -- paired and unjudged interventions --------------------------------------------------------


def test_unjudged_and_paired_interventions_by_hand():
    # a: the shielded car outlives its twin (12 ticks vs 9); overrides at ticks 1-2 and 6-10,
    # of which 9 and 10 come after the twin's end. b: no override. c: no override, no twin.
    shielded = [
        _record("a", 12, log=_log(12, [[1, 3], [6, 11]])),
        _record("b", 10, log=_log(10, [])),
        _record("c", 10, log=_log(10, [])),
    ]
    baseline = [_record("a", 9, crash_tick=9), _record("b", 10)]
    s = intervention_summary(shielded, baseline, horizon_ticks=3)
    assert s["interventions"] == 7 and s["ticks"] == 32
    assert s["unjudged_interventions"] == 2
    assert s["paired_ticks"] == 9 + 10  # c has no twin
    assert s["paired_intervention_rate"] == pytest.approx(5 / 19)
    # the existing keys keep their meaning: the unjudged ticks 9, 10 count as false
    assert s["false_interventions"] == 4 and s["intervention_rate"] == pytest.approx(7 / 32)
    own = intervention_summary(shielded, None, horizon_ticks=3)
    assert own["unjudged_interventions"] == 0 and own["paired_ticks"] == 32
    assert own["paired_intervention_rate"] == own["intervention_rate"]


@settings(max_examples=60, deadline=None)
@given(
    episodes=st.lists(
        st.tuples(
            st.integers(1, 30),
            st.integers(1, 30),
            st.lists(st.tuples(st.integers(0, 29), st.integers(1, 5)), max_size=4),
        ),
        min_size=1,
        max_size=5,
    )
)
def test_paired_and_unjudged_split_the_interventions(episodes):
    shielded, baseline = [], []
    paired_ticks = 0
    for i, (ticks, twin_ticks, raw) in enumerate(episodes):
        intervals, last = [], 0
        for start, length in sorted(raw):  # disjoint [start, end) within the episode
            a = max(start, last)
            b = min(a + length, ticks)
            if a < b:
                intervals.append([a, b])
                last = b
        shielded.append(_record(f"r{i}", ticks, log=_log(ticks, intervals)))
        baseline.append(_record(f"r{i}", twin_ticks))
        paired_ticks += min(ticks, twin_ticks)
    s = intervention_summary(shielded, baseline, horizon_ticks=3)
    assert s["paired_ticks"] == paired_ticks
    paired = round(s["paired_intervention_rate"] * paired_ticks)
    assert paired + s["unjudged_interventions"] == s["interventions"]
    assert s["unjudged_interventions"] <= s["false_interventions"]


# -- one smoke run through the stage ----------------------------------------------------------


def test_smoke_run_with_the_driven_rule(tmp_path):
    out = tmp_path / "smoke"
    preset = pipeline.PRESETS["smoke"].replace(
        rows=["baseline_oracle_shield"], shield_rule="driven"
    )
    pipeline.run_pipeline(preset, out, progress=False, log=[].append)
    results = json.loads((out / "results.json").read_text())
    cal = results["config"]["diagnosis"]["shield_calibration"]
    assert cal["config"]["shield_rule"] == "driven"
    oracle = cal["oracle"]
    assert oracle["rule"] == "driven"
    if oracle["replayed"]["threshold"] is not None:
        ladder = oracle["ladder"]
        assert ladder[0] == oracle["replayed"]["threshold"]
        assert all(b > a for a, b in zip(ladder, ladder[1:], strict=False))
        rows = oracle["driven"]
        assert [r["threshold"] for r in rows] == ladder[: len(rows)]
        assert all(r["episodes"] == len(cal["routes"]) for r in rows)
        assert oracle["used"] == oracle["threshold"] in ladder
        assert oracle["fallback"] == (not oracle["within_budget"])
        assert (oracle["rate"] <= 0.1) == oracle["within_budget"]
    assert cal["token"]["driven"] is None  # no token shield row: its ladder is not driven
    driven = json.loads((out / "eval" / "calibration_driven_records.json").read_text())
    assert all(k.startswith("oracle@") for k in driven)
    summary = results["config"]["diagnosis"]["shield"]["baseline_oracle_shield"]
    assert summary["threshold"] == oracle["used"]
    assert {"unjudged_interventions", "paired_ticks", "paired_intervention_rate"} <= set(summary)


def test_shield_oracle_flag_reaches_the_calibration_and_the_row(monkeypatch, tmp_path):
    from vlaad_plugin.pipeline.presets import DIAGNOSIS_FIELDS

    parser = argparse.ArgumentParser()
    demo_cli.add_arguments(parser)
    assert parser.parse_args([]).shield_oracle is None
    seen = {}

    def fake_pipeline(preset, out, **kwargs):
        seen["preset"] = preset
        raise ValueError("stop here")

    monkeypatch.setattr(demo_cli, "run_pipeline", fake_pipeline)
    args = parser.parse_args(
        ["--preset", "smoke", "--out", str(tmp_path), "--shield-oracle", "lookahead"]
    )
    assert demo_cli.run(args) == 2 and seen["preset"].shield_oracle == "lookahead"
    assert "shield_oracle" in DIAGNOSIS_FIELDS  # another oracle re-runs the diagnosis stage only
    with pytest.raises(ValueError, match="shield_oracle"):
        pipeline.PRESETS["quick"].replace(shield_oracle="ballistic")
    with pytest.raises(ValueError, match="shield_oracle"):
        D.DiagnosisConfig(shield_oracle="ballistic")
    assert D.DiagnosisConfig.from_preset(pipeline.PRESETS["quick"], 20).oracle() == ()
    config = D.DiagnosisConfig.from_preset(seen["preset"], 20)
    assert config.oracle() == (("model", "lookahead"), ("period_ticks", D.ORACLE_PERIOD_TICKS))
    # the row's shield reads it, the token row does not
    row = D.shield_factory(SimpleNamespace(), "oracle", 0.5, None, config)
    assert (row.source().config.model, row.source().config.period_ticks) == ("lookahead", 5)
    assert D.shield_factory(SimpleNamespace(), "token", 0.5, "/s", config).oracle == ()
    # ... and so does the calibration's "oracle" trace, which picks the row's threshold
    traced = {}

    def fake_evaluate(factories, routes, seeds, rollout, *, executor, progress):
        traced.update(factories)
        raise RuntimeError("traced")

    monkeypatch.setattr(D, "evaluate", fake_evaluate)
    recipe = SimpleNamespace(agent_factory=lambda policy, scorer: SimpleNamespace())
    ctx = SimpleNamespace(
        policy_dirs={"baseline": "/p"},
        scorer_dirs={"vlaad_mil": "/s"},
        train_configs=["highway/v0"],
        preset=pipeline.PRESETS["smoke"],
    )
    with pytest.raises(RuntimeError, match="traced"):
        D.calibrate_shields(
            recipe,
            ctx,
            SimpleNamespace(frame_stride=5),
            executor=None,
            progress=False,
            config=config,
        )
    assert traced["calibration"].oracle_config == config.oracle()
    # the brake filter reads every tick's proposal, over the braking time
    brake = D.DiagnosisConfig(shield_oracle="brake")
    source = D.shield_factory(SimpleNamespace(), "oracle", 0.01, None, brake).source()
    assert source.wants_proposal and source.config.period_ticks == 1
    assert (source.config.model, source.config.horizon_s) == ("brake", BRAKE_HORIZON_S)
