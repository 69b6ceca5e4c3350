"""A shield switched on per road type (`closedloop.scenario_gate`), and the probe's --gate."""

from __future__ import annotations

import itertools
import json

import pytest
from benchmark_scripts import benchmark
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.closedloop import tables
from vlaad_plugin.closedloop.metrics import aggregate, episode_record
from vlaad_plugin.closedloop.scenario_gate import (
    GATE_KEYS,
    choose_gate,
    gate,
    gate_label,
    overridden_share,
    road_of,
)

SCENARIOS = ("highway", "highway-blocked", "merge", "roundabout")
CONTACT = {"type": "vehicle", "tick": 3, "time_s": 0.15}


def _episode(route: str, seed: int, km: float, crashed: bool, ticks: int, overridden: int | None):
    extra = {"scenario": route.split("@")[0], "ticks": ticks}
    if overridden is not None:
        extra["token_stats"] = {
            "shield_episode": {
                "ticks": ticks,
                "interventions": overridden,
                "engagements": int(overridden > 0),
                "intervals": [[0, overridden]] if overridden else [],
            }
        }
    return episode_record(
        route=route,
        seed=seed,
        distance_m=1000.0 * km,
        route_length_m=1000.0,
        infractions=[CONTACT] if crashed else [],
        **extra,
    )


@st.composite
def probes(draw):
    """A baseline row and a shield row on the same routes and seeds, 1-3 scenarios."""
    n = draw(st.integers(1, 6))
    scenarios = draw(st.lists(st.sampled_from(SCENARIOS), min_size=n, max_size=n))
    base, shield = [], []
    for i, scenario in enumerate(scenarios):
        route = f"{scenario}/v3@{9_900_000 + i}"
        for seed in range(draw(st.integers(1, 2))):
            ticks = draw(st.integers(10, 60))
            base.append(
                _episode(route, seed, draw(st.floats(0.05, 1.0)), draw(st.booleans()), ticks, None)
            )
            s_ticks = draw(st.integers(10, 60))
            shield.append(
                _episode(
                    route,
                    seed,
                    draw(st.floats(0.05, 1.0)),
                    draw(st.booleans()),
                    s_ticks,
                    draw(st.integers(0, s_ticks)),
                )
            )
    return base, shield


@settings(max_examples=60, deadline=None)
@given(probes(), st.sampled_from(sorted(GATE_KEYS)), st.data())
def test_a_gated_shield_is_its_own_episodes_where_on_and_the_baselines_elsewhere(probe, by, data):
    base, shield = probe
    key = GATE_KEYS[by]
    present = sorted({key(r) for r in shield})
    on = data.draw(st.lists(st.sampled_from(present), unique=True))
    gated = gate(shield, base, on, by)
    assert [(r["route"], r["seed"]) for r in gated] == [(r["route"], r["seed"]) for r in shield]
    twins = {(r["route"], r["seed"]): r for r in base}
    for mine, own in zip(gated, shield, strict=True):
        want = own if key(own) in on else twins[(own["route"], own["seed"])]
        assert {k: v for k, v in mine.items() if k != "shield"} == {
            k: v for k, v in want.items() if k != "shield"
        }
    # everywhere: the shield row itself; nowhere: the baseline, nothing overridden
    assert gate(shield, base, present, by) == shield
    nowhere = gate(shield, base, [], by)
    assert aggregate(nowhere) == aggregate(base) and overridden_share(nowhere) == 0.0
    # the overridden share is the gated roads' overrides over all driven ticks
    mine = [r for r in shield if key(r) in on]
    over = sum(r["token_stats"]["shield_episode"]["interventions"] for r in mine)
    driven = sum(r["ticks"] for r in mine) + sum(
        twins[(r["route"], r["seed"])]["ticks"] for r in shield if key(r) not in on
    )
    assert overridden_share(gated) == pytest.approx(over / driven)


@settings(max_examples=40, deadline=None)
@given(probes(), st.floats(0.0, 1.0), st.sampled_from(sorted(GATE_KEYS)))
def test_the_chosen_gate_is_the_best_subset_within_the_budget(probe, budget, by):
    base, shield = probe
    chosen = choose_gate(shield, base, budget, by)
    present = sorted({GATE_KEYS[by](r) for r in shield})
    subsets = [list(s) for k in range(len(present) + 1) for s in itertools.combinations(present, k)]
    assert [c["on"] for c in chosen["candidates"]] == subsets
    assert chosen["overridden"] <= budget and chosen["by"] == by
    for subset in subsets:  # brute force over the gated rows themselves
        records = gate(shield, base, subset, by)
        if overridden_share(records) <= budget:
            assert chosen["col_per_km"] <= aggregate(records)["col_per_km"]


def _pair():
    """A crash on a motorway the shield avoids at 4 of 40 ticks; a merge it only costs 8."""
    base = [
        _episode("highway/v3@1", 0, 1.0, True, 40, None),
        _episode("merge/v3@2", 0, 1.0, False, 40, None),
    ]
    shield = [
        _episode("highway/v3@1", 0, 1.0, False, 40, 4),
        _episode("merge/v3@2", 0, 1.0, True, 40, 8),
    ]
    return base, shield


def test_choose_gate_prefers_fewer_overrides_and_refuses_bad_input():
    base, shield = _pair()
    assert [road_of(r) for r in shield] == ["motorway", "motorway on-ramp"]
    chosen = choose_gate(shield, base, 0.5)
    assert chosen["on"] == ["motorway"] and chosen["col_per_km"] == 0.0
    assert chosen["overridden"] == pytest.approx(4 / 80)
    assert choose_gate(shield, base, 0.0)["on"] == []  # nothing fits: the baseline
    # a blocked motorway is a motorway to the road gate, its own place to the scenario gate
    blocked = [dict(r, scenario="highway-blocked/v3") for r in shield[:1]]
    assert {road_of(r) for r in blocked + shield[:1]} == {"motorway"}
    assert gate(blocked, base, ["motorway"]) == blocked
    assert (
        gate(blocked + shield[1:], base, ["merge"], "scenario")[0]["shield"]["interventions"] == 0
    )
    with pytest.raises(ValueError, match="budget"):
        choose_gate(shield, base, 1.5)
    with pytest.raises(ValueError, match="no episodes on"):
        gate(shield, base, ["intersection"])
    with pytest.raises(ValueError, match="no baseline episode"):
        gate(shield, base[:1], ["motorway"])
    with pytest.raises(ValueError, match="by must be one of"):
        gate(shield, base, ["motorway"], "lane")
    assert gate_label("baseline_oracle_shield", ["roundabout", "motorway"]) == (
        "baseline_oracle_shield[motorway+roundabout]"
    )


def test_the_probe_gates_its_tables_and_chooses_on_its_files(tmp_path, capsys):
    bench = benchmark("probe_fresh_routes")
    base, shield = _pair()
    row = "baseline_oracle_shield"
    records = {"baseline": base, row: shield}
    found = {
        "pipeline_seed": 0,
        "seed_base": 1,
        "seeds": [0],
        "routes": [],
        "safe_action": "expert",
        "oracle": {},
        "thresholds": {row: 0.5},
        "records": records,
        **bench.summarize(records, [row], 60),
    }
    on = bench.gated(found, ["motorway"])
    name = f"{row}[motorway]"
    assert on["thresholds"] == {name: 0.5} and set(on["rows"]) == {"baseline", name}
    assert on["rows"][name]["col_per_km"] == 0.0 and on["rows"][name]["km"] == 2.0
    assert on["interventions"][name]["interventions"] == 4
    assert "| pretrained + shield (oracle) on motorway |" in tables.scenario_table(
        {"rows": on["records"]}
    )
    path = tmp_path / "probe.json"
    path.write_text(json.dumps(found))
    assert bench.main(["--table", f"TF++={path}", "--gate", "motorway"]) == 0
    assert "| TF++ | oracle (expert) | 0.500 | 5.0 % (5.0 %) | 0.50 → 0.00 (-100 %) |" in (
        capsys.readouterr().out
    )
    assert bench.main(["--table", f"TF++={path}", "--choose-gate", "0.1"]) == 0
    assert (
        f"| TF++ | {row} | motorway | 5.0 % | 0.50 → 0.00 (-100 %) "
        "| nowhere (the baseline): 0.0 %, 0.50 |"
    ) in capsys.readouterr().out
    args = ["--table", f"TF++={path}", "--gate-by", "scenario", "--choose-gate", "0.1"]
    assert bench.main(args) == 0
    assert f"| TF++ | {row} | highway | 5.0 % |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(["--table", f"TF++={path}", "--gate", "intersection"])
