"""Closed-loop metrics, the Wilcoxon test, routes, a real rollout and the results.json schema."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.closedloop import metrics as M
from vlaad_plugin.closedloop import report as R
from vlaad_plugin.closedloop import stats as S
from vlaad_plugin.closedloop.routes import Route, episode_seed, interleave_scenarios, make_routes


def _inf(*types):
    return [{"type": t} for t in types]


# ---------------------------------------------------------------------------------- metrics
def test_lb21_penalty_matches_the_paper_coefficients():
    assert M.infraction_penalty([]) == 1.0
    assert M.infraction_penalty(_inf("pedestrian")) == pytest.approx(1 / 2.0)
    assert M.infraction_penalty(_inf("vehicle")) == pytest.approx(1 / 1.7)
    assert M.infraction_penalty(_inf("layout")) == pytest.approx(1 / 1.6)
    # 1 pedestrian + 2 vehicles + 1 layout: 1 / (1 + 1.0 + 1.4 + 0.6)
    assert M.infraction_penalty(
        _inf("pedestrian", "vehicle", "vehicle", "layout")
    ) == pytest.approx(0.25)
    assert M.infraction_penalty({"vehicle": 3}) == pytest.approx(1 / 3.1)


def test_multiplicative_form_differs_from_lb21():
    three = _inf("vehicle", "vehicle", "vehicle")
    lb21 = M.infraction_penalty(three)
    product = M.infraction_penalty_product(three)
    assert lb21 == pytest.approx(1 / 3.1)  # hyperbolic
    assert product == pytest.approx(0.6**3)  # geometric
    assert product < lb21
    # one infraction: comparable; ten: the product form is ~0 while LB 2.1 stays > 0.1
    assert M.infraction_penalty_product(_inf("pedestrian")) == pytest.approx(0.5)
    assert (
        M.infraction_penalty_product({"vehicle": 10})
        < 0.01
        < 0.1
        < M.infraction_penalty({"vehicle": 10})
    )


@settings(max_examples=30, deadline=None)
@given(st.dictionaries(st.sampled_from(M.INFRACTION_TYPES), st.integers(0, 6), max_size=5))
def test_penalties_are_in_range_and_monotone(counts):
    lb21 = M.infraction_penalty(counts)
    prod = M.infraction_penalty_product(counts)
    assert 0.0 < lb21 <= 1.0 and 0.0 < prod <= 1.0
    more = dict(counts)
    more["vehicle"] = more.get("vehicle", 0) + 1
    assert M.infraction_penalty(more) < lb21
    assert M.infraction_penalty_product(more) < prod


def test_stuck_costs_route_completion_not_penalty_and_unknown_types_raise():
    assert M.infraction_penalty(_inf("stuck")) == 1.0
    with pytest.raises(ValueError, match="unknown infraction type"):
        M.infraction_penalty(_inf("red_light"))
    with pytest.raises(ValueError, match="'type'"):
        M.infraction_penalty([{"kind": "vehicle"}])


def test_route_completion_and_driving_score():
    assert M.route_completion(50.0, 200.0) == pytest.approx(25.0)
    assert M.route_completion(500.0, 200.0) == 100.0
    assert M.route_completion(10.0, 200.0, completed=True) == 100.0
    assert M.driving_score(80.0, 0.5) == pytest.approx(40.0)
    with pytest.raises(ValueError, match="percentage"):
        M.driving_score(150.0, 0.5)
    with pytest.raises(ValueError, match="route_length_m"):
        M.route_completion(1.0, 0.0)


def _record(route, seed, dist, infractions, length=200.0):
    return M.episode_record(
        route=route,
        seed=seed,
        distance_m=dist,
        route_length_m=length,
        infractions=_inf(*infractions),
    )


def test_constructed_episodes_aggregate():
    recs = [
        _record("a", 0, 100.0, ["vehicle"]),  # RC 50, IS 1/1.7
        _record("a", 1, 200.0, []),  # RC 100, IS 1
        _record("b", 0, 50.0, ["pedestrian"]),  # RC 25, IS 0.5
        _record("b", 1, 150.0, ["stuck"]),  # RC 75, IS 1
    ]
    assert recs[0]["driving_score"] == pytest.approx(50 / 1.7)
    agg = M.aggregate(recs)
    assert agg["km"] == pytest.approx(0.5 / 2)  # 0.5 km total, 2 seeds
    assert agg["collisions"] == 2
    assert agg["col_per_km"] == pytest.approx(2 / 0.5)
    assert agg["rc"] == pytest.approx(62.5)
    assert agg["is"] == pytest.approx((1 / 1.7 + 1 + 0.5 + 1) / 4)
    assert agg["ds"] == pytest.approx((50 / 1.7 + 100 + 12.5 + 75) / 4)
    assert agg["routes"] == 2 and agg["seeds"] == [0, 1]
    assert agg["infractions"] == {"pedestrian": 1, "stuck": 1, "vehicle": 1}


# ------------------------------------------------------------------------------ statistics
def test_wilcoxon_on_known_data():
    # Differences 1..8, all positive: W = 36 (every rank), exact one-sided p = 1 / 2^8.
    a = np.arange(1.0, 9.0) + 10.0
    b = np.full(8, 10.0)
    res = S.wilcoxon_greater(a, b)
    assert res["W"] == 36.0
    assert res["p"] == pytest.approx(1 / 256)
    assert res["n"] == 8 and res["mean_diff"] == pytest.approx(4.5)
    # Reversed: W = 0, p = P(W >= 0) = 1.
    rev = S.wilcoxon_greater(b, a)
    assert rev["W"] == 0.0 and rev["p"] == pytest.approx(1.0)
    # Mixed signs: differences +1, -2, +3, +4, -5 -> W+ = 1 + 3 + 4 = 8; of the 32 sign patterns
    # of ranks 1..5, 16 have W+ >= 8 (the null distribution is symmetric about 7.5).
    mixed = S.wilcoxon_greater([1, -2, 3, 4, -5], [0, 0, 0, 0, 0])
    assert mixed["W"] == 8.0
    assert mixed["p"] == pytest.approx(16 / 32)


def test_wilcoxon_all_ties_and_bad_input():
    res = S.wilcoxon_greater([1.0, 2.0], [1.0, 2.0])
    assert res["W"] == 0.0 and res["p"] == 1.0 and res["n_nonzero"] == 0
    with pytest.raises(ValueError, match="same length"):
        S.wilcoxon_greater([1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        S.wilcoxon_greater([float("nan")], [1.0])


def test_compare_rows_pairs_routes_on_mean_ds_over_seeds():
    def rows_for(ds_by_route):
        return [
            {"route": r, "seed": s, "driving_score": v}
            for r, vals in ds_by_route.items()
            for s, v in enumerate(vals)
        ]

    routes = [f"r{i}" for i in range(6)]
    rows = {
        "baseline": rows_for({r: [10.0, 20.0] for r in routes}),  # mean 15
        "finetune_vlaad_mil": rows_for({r: [15.0 + i, 17.0 + i] for i, r in enumerate(routes)}),
        "finetune_no_token": rows_for({r: [15.0, 15.0] for r in routes}),
    }
    tests = {(t["a"], t["b"]): t for t in S.compare_rows(rows)}
    mil_vs_base = tests[("finetune_vlaad_mil", "baseline")]
    assert mil_vs_base["n"] == 6 and mil_vs_base["W"] == 21.0  # all 6 routes better
    assert mil_vs_base["p"] == pytest.approx(1 / 64)
    assert tests[("finetune_no_token", "baseline")]["p"] == 1.0  # identical means
    assert ("finetune_vlaad", "baseline") not in tests  # row absent -> skipped


# ----------------------------------------------------------------------------------- routes
def test_routes_cycle_configs_with_distinct_seeds():
    routes = make_routes(["merge/v3", "intersection/v3"], 5, duration_s=10.0)
    assert [r.config_name for r in routes] == ["merge/v3", "intersection/v3"] * 2 + ["merge/v3"]
    assert len({r.seed for r in routes}) == 5
    assert routes[0].duration_s == 10.0 and routes[0].goal.kind == "road"  # past the barrier
    assert routes[1].goal.kind == "exit"  # the planned exit
    assert Route.from_dict(routes[1].to_dict()) == routes[1]
    assert episode_seed(5, 0) == 5 and episode_seed(5, 1) != episode_seed(5, 2)
    with pytest.raises(ValueError, match="'<scenario>/v<variant>'"):
        make_routes(["merge"], 1)
    with pytest.raises(ValueError, match="variant"):
        Route("merge", 9, 0, 10.0)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(["highway", "merge", "roundabout", "x-y"]), st.integers(0, 5)),
        max_size=15,
    )
)
def test_interleave_scenarios_covers_every_scenario_first(pairs):
    configs = [f"{s}/v{v}" for s, v in pairs]
    out = interleave_scenarios(configs)
    assert sorted(out) == sorted(set(configs))  # a permutation of the distinct configurations
    scenarios = {c.rpartition("/v")[0] for c in configs}
    for k in range(len(out) + 1):
        assert len({c.rpartition("/v")[0] for c in out[:k]}) == min(k, len(scenarios))


def test_rollout_constant_agent_on_a_real_route():
    from vlaad_plugin.closedloop.rollout import ConstantAgentFactory, RolloutConfig, evaluate

    routes = make_routes(["merge/v3"], 1, duration_s=1.5)
    cfg = RolloutConfig(frame_size=32, record_frames=True)
    out = evaluate(
        {"idle": ConstantAgentFactory(), "brake": ConstantAgentFactory((-1.0, 0.0))},
        routes,
        [0],
        cfg,
        workers=1,
        progress=False,
    )
    idle, brake = out["idle"][0], out["brake"][0]
    for rec in (idle, brake):
        assert set(R.RECORD_KEYS) <= set(rec)
        assert 0.0 <= rec["route_completion"] <= 100.0
        assert rec["frames"].shape[1:] == (32, 32, 3) and rec["frames"].dtype == np.uint8
        assert rec["route"] == routes[0].name
    assert brake["km"] < idle["km"]  # braking drives less far
    assert brake["progress_m"] < idle["progress_m"]
    # On the ramp, driving straight on is progress along the planned route.
    assert idle["progress_m"] == pytest.approx(1000.0 * idle["km"], rel=1e-2)
    assert idle["route_completion"] == pytest.approx(
        100.0 * idle["progress_m"] / idle["route_length_m"]
    )


# ---------------------------------------------------------------------------------- report
def _fake_rows():
    rng = np.random.default_rng(0)
    rows = {}
    for k, name in enumerate(R.ROWS):
        rows[name] = [
            _record(
                f"merge/v3@{r}",
                s,
                float(rng.uniform(20, 200)),
                ["vehicle"] if (r + s + k) % 3 == 0 else [],
            )
            for r in range(5)
            for s in range(2)
        ]
    return rows


def test_results_json_schema_and_recompute(tmp_path):
    rows = _fake_rows()
    results = R.build_results(
        rows,
        S.compare_rows(rows),
        routes=[{"name": f"merge/v3@{r}"} for r in range(5)],
        seeds=[0, 1],
        config={"preset": "test"},
        versions={"numpy": np.__version__},
        timings={
            "per_tick_ms": {
                n: {"policy": 1.0, "token": 0.5, "sim": 2.0, "render": 1.0} for n in R.ROWS
            }
        },
    )
    path = R.write_results_json(results, tmp_path / "results.json")
    loaded = json.loads(path.read_text())
    R.validate_results(loaded)
    again = R.recompute_summary(loaded)
    for name in R.ROWS:
        for key in ("km", "col_per_km", "rc", "is", "ds"):
            assert again[name][key] == pytest.approx(loaded["summary"][name][key])
    assert {t["b"] for t in loaded["wilcoxon"]} >= {"baseline", "finetune_no_token"}
    md = R.results_markdown(loaded)
    assert "| Method | km ↑ | Col/km ↓ | RC ↑ | IS ↑ | DS ↑ |" in md
    assert "| comparison (one-sided) | routes (non-zero) | ΔDS | 95 % CI of ΔDS |" in md
    assert "All 4 rows tie on" in md and "ties" in loaded
    ds = loaded["summary"]["finetune_vlaad_mil"]["ds"]
    assert f"{ds:.2f}" in md
    broken = dict(loaded, rows={k: v for k, v in loaded["rows"].items() if k != "baseline"})
    with pytest.raises(ValueError, match="baseline"):
        R.validate_results(broken)
    bad_rc = json.loads(path.read_text())
    bad_rc["rows"]["baseline"][0]["route_completion"] = 0.5 * 1000
    with pytest.raises(ValueError, match="0-100"):
        R.validate_results(bad_rc)


def test_scenario_table_splits_every_row_by_scenario():
    from vlaad_plugin.closedloop import tables

    def shielded(rec, ticks, interventions):
        return dict(
            rec, token_stats={"shield_episode": {"ticks": ticks, "interventions": interventions}}
        )

    base = [
        _record("merge/v3@0", 0, 100.0, ["vehicle"]),  # merge: 1 collision in 0.3 km
        _record("merge/v3@1", 0, 200.0, []),
        _record("highway/v1@2", 0, 50.0, ["vehicle"]),  # highway: 1 in 0.05 km
    ]
    shield = [
        shielded(_record("merge/v3@0", 0, 200.0, []), 100, 10),  # merge: 0 in 0.4 km, 10/200
        shielded(_record("merge/v3@1", 0, 200.0, []), 100, 10),
        shielded(_record("highway/v1@2", 0, 100.0, ["vehicle"]), 50, 25),  # 1 in 0.1 km, 50 %
    ]
    md = tables.scenario_table({"rows": {"baseline": base, "baseline_oracle_shield": shield}})
    lines = md.splitlines()
    assert lines[0] == "| row | highway | merge |"
    ds_merge = (50 / 1.7 + 100) / 2
    assert lines[2] == f"| pretrained (baseline) | 20.0 / {25 / 1.7:.1f} | 3.3 / {ds_merge:.1f} |"
    assert lines[3] == (
        f"| pretrained + shield (oracle) | 10.0 / {50 / 1.7:.1f} (50 %) | 0.0 / 100.0 (10 %) |"
    )
    swept = tables.scenario_table(
        {"rows": {"baseline": base, "baseline_oracle_shield@0.3": shield}}
    )
    assert swept.splitlines()[3] == lines[3].replace("(oracle) |", "(oracle) at 0.3 |")
    only_merge = {"rows": {"baseline": base, "baseline_shield": shield[:2]}}
    assert tables.scenario_table(only_merge).splitlines()[3].endswith("| – | 0.0 / 100.0 (10 %) |")
    with pytest.raises(ValueError, match="no shield log"):
        tables.scenario_table({"rows": {"baseline": base, "baseline_shield": base}})


def test_plots_and_gif_are_written(tmp_path):
    rows = _fake_rows()
    results = R.build_results(rows, [], routes=[], seeds=[0, 1], config={}, versions={})
    png = R.plot_ds_per_route(results, tmp_path / "ds.png")
    assert png.stat().st_size > 1000
    trace = R.plot_risk_traces({"MIL": [0.1, 0.5, 0.9]}, 4.0, tmp_path / "r.png", collision_s=0.5)
    assert trace.stat().st_size > 1000
    frames = np.zeros((3, 16, 16, 3), np.uint8)
    gif = R.write_risk_gif(
        frames, {"MIL": [0.1, 0.5, 0.9]}, 4.0, tmp_path / "e.gif", collision_frame=2
    )
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 3
    assert not math.isnan(results["summary"]["baseline"]["ds"])


def test_cached_agent_rebuilds_after_the_checkpoint_is_replaced(tmp_path):
    import dataclasses
    import shutil

    from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory, cached_agent

    builds = []

    @dataclasses.dataclass(frozen=True)
    class Counting(CheckpointAgentFactory):
        def build(self):
            builds.append(self.policy_dir)
            return object()

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    factory, cache = Counting(str(ckpt)), {}
    first = cached_agent(factory, cache)
    assert cached_agent(factory, cache) is first and len(builds) == 1
    # A re-trained checkpoint is written as a new directory put in place of the old one.
    new = tmp_path / "new"
    new.mkdir()
    (new / "model.safetensors").write_bytes(b"x")
    shutil.rmtree(ckpt)
    new.rename(ckpt)
    assert cached_agent(factory, cache) is not first and len(builds) == 2
    assert len(cache) == 1  # the stale agent is dropped
    assert factory != CheckpointAgentFactory(str(ckpt))  # factories of other classes differ


def test_warmup_hands_over_from_the_expert_to_the_agent():
    from vlaad_plugin.closedloop.rollout import (
        ConstantAgentFactory,
        ExpertAgentFactory,
        RolloutConfig,
        WarmupAgentFactory,
        evaluate,
    )

    brake = ConstantAgentFactory((-1.0, 0.0))
    routes = make_routes(["merge/v3"], 1, duration_s=2.0)
    out = evaluate(
        {
            "expert": ExpertAgentFactory(),
            "brake": brake,
            "all_warmup": WarmupAgentFactory(brake, 10**6),  # the expert never hands over
            "no_warmup": WarmupAgentFactory(brake, 0),
            "handover": WarmupAgentFactory(brake, 20),  # 1 s of expert, then the brake
        },
        routes,
        [0],
        RolloutConfig(frame_size=32, record_risk=False),
        workers=1,
        progress=False,
    )

    def same(a, b):
        keys = set(a) - {"timing_ms"}
        return {k: a[k] for k in keys} == {k: b[k] for k in keys}

    (expert,), (braked,) = out["expert"], out["brake"]
    assert same(out["all_warmup"][0], expert)
    assert same(out["no_warmup"][0], braked)
    assert braked["progress_m"] < out["handover"][0]["progress_m"] < expert["progress_m"]
    with pytest.raises(ValueError, match="ticks"):
        WarmupAgentFactory(brake, -1)
    with pytest.raises(TypeError, match="ticks"):
        WarmupAgentFactory(brake, 2.0)
