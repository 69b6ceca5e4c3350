"""The issue-15 levers, each a named option off by default: the logit as the risk input and a
learning-rate scale for the ``risk_*`` parameters (TF++ recipe), and ``vlaad levers``, which
fine-tunes and evaluates them on a finished run's routes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from _backends import tiny_driving_data
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.adapters.tfpp import (
    RISK_INPUTS,
    from_pretrained,
    inject_risk,
    is_risk_injected,
    risk_parameters,
)
from vlaad_plugin.cli import main
from vlaad_plugin.closedloop.rollout import RolloutConfig
from vlaad_plugin.closedloop.routes import Route, make_routes
from vlaad_plugin.closedloop.stats import route_means, wilcoxon_greater
from vlaad_plugin.executors import SerialExecutor
from vlaad_plugin.pipeline import PRESETS, lever_seeds
from vlaad_plugin.pipeline import lever_results as R
from vlaad_plugin.pipeline import lever_spec as S
from vlaad_plugin.pipeline import levers as L
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.base import check_paper_levers
from vlaad_plugin.recipes.diagnosis import SwappedTokenAgentFactory
from vlaad_plugin.recipes.tfpp import demos
from vlaad_plugin.recipes.tfpp.agent import TFPPAgentFactory
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset
from vlaad_plugin.recipes.tfpp.recipe import TFPPRecipe
from vlaad_plugin.recipes.tfpp.training import (
    BCConfig,
    finetune,
    risk_movement,
    risk_sample_weight,
    train_bc,
)
from vlaad_plugin.scorer import ScorerConfig, VLAADScorer

CFG = TFPPConfig.tiny()


def _inputs(b: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (b, 32, 32, 3), generator=g, dtype=torch.uint8)
    return image, torch.rand(b, generator=g) * 10, torch.randint(0, 4, (b,), generator=g)


def test_logit_input_is_exact_at_init_and_reads_the_logit(tmp_path):
    policy = TFPPStylePolicy(CFG, seed=0).eval()
    patched = inject_risk(policy, risk_input="logit").eval()
    image, speed, command = _inputs()
    risk = torch.tensor([0.0, 0.3, 1.0])
    with torch.no_grad():
        ref = policy(image, speed, command).waypoints
        out = patched(image, speed, command, risk=risk).waypoints
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)  # the split token: fp32 rounding
        torch.nn.init.normal_(patched.risk_encoder[2].weight)
        moved = patched(image, speed, command, risk=risk).waypoints
        prob = inject_risk(policy, risk_input="probability").eval()
        prob.risk_encoder.load_state_dict(patched.risk_encoder.state_dict())
        assert not torch.allclose(prob(image, speed, command, risk=risk).waypoints, moved)
    patched.save_pretrained(tmp_path / "ckpt")
    again = from_pretrained(tmp_path / "ckpt")
    assert again.risk_injection_settings["risk_input"] == "logit"
    with torch.no_grad():
        assert torch.equal(again(image, speed, command, risk=risk).waypoints, moved)
    with pytest.raises(ValueError, match="risk_input"):
        inject_risk(policy, risk_input="odds")


def _data(n: int = 12, seed: int = 0) -> DrivingDataset:
    return tiny_driving_data(n, seed)


def _one_step(scale: float):
    policy = inject_risk(TFPPStylePolicy(CFG, seed=0))
    before = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    config = BCConfig(batch_size=12, risk_lr_scale=scale, grad_clip=0.0)
    data = _data()
    risk = np.linspace(0, 1, len(data)).astype(np.float32)
    train_bc(policy, data, epochs=1, config=config, risk=risk, log=None)
    return before, policy


def test_risk_lr_scale_scales_only_the_risk_parameters():
    before, one = _one_step(1.0)
    _, ten = _one_step(10.0)
    risk_keys = set(risk_parameters(one))
    s1, s10 = one.state_dict(), ten.state_dict()
    for k in s1:
        if k in risk_keys:
            d1, d10 = (s1[k] - before[k]).abs().max(), (s10[k] - before[k]).abs().max()
            if d1 > 0:  # Adam's first step is ~lr per weight: 10x the lr, ~10x the move
                assert 5.0 < float(d10 / d1) < 15.0, k
        else:
            assert torch.equal(s1[k], s10[k]), k  # same lr, same gradients on step 1
    assert BCConfig().risk_lr_scale == 1.0
    with pytest.raises(ValueError, match="risk_lr_scale"):
        BCConfig(risk_lr_scale=0.0)


def test_levers_are_named_preset_options_refused_where_not_implemented():
    smoke = PRESETS["smoke"]
    assert (smoke.risk_lr_scale, smoke.risk_input) == (1.0, "probability")
    lever = smoke.replace(risk_lr_scale=10.0, risk_input="logit")
    check_paper_levers(smoke, "sb3")
    with pytest.raises(ValueError, match="risk_lr_scale=10.0, risk_input='logit'"):
        check_paper_levers(lever, "sb3")
    with pytest.raises(ValueError, match="risk_input"):
        smoke.replace(risk_input="odds")
    with pytest.raises(ValueError, match="finetune_seed_offset=1"):
        check_paper_levers(smoke.replace(finetune_seed_offset=1), "lerobot")
    with pytest.raises(ValueError, match="finetune_seed_offset"):
        smoke.replace(finetune_seed_offset=-1)


# ---- `vlaad levers` (vlaad_plugin.pipeline.levers) ---------------------------------------------


def test_parse_levers_names_combinations_and_rows():
    levers = S.parse_levers("lr100:oracle, lr10 ,logit:mil,set4x+lr100:mil,lr100:mil")
    by_name = {lv.name: lv for lv in levers}
    assert [lv.name for lv in levers] == ["lr100", "lr10", "logit", "set4x+lr100"]
    assert by_name["lr100"].rows == ("oracle", "mil")  # two items, one lever, in order given
    assert by_name["lr100"].risk_lr_scale == 100.0
    assert by_name["lr10"].rows == S.DEFAULT_ROWS
    assert (by_name["logit"].risk_input, by_name["logit"].rows) == ("logit", ("mil",))
    combo = by_name["set4x+lr100"]
    assert (combo.set_scale, combo.risk_lr_scale, combo.risk_input) == (4, 100.0, "probability")
    assert combo.rows == ("no_token", "mil")  # a set lever brings its own control
    assert combo.control() == "set4x+lr100/finetune_no_token"
    assert by_name["lr10"].control() == "paper/finetune_no_token"
    assert by_name["lr10"].cell("oracle") == "lr10/finetune_oracle"
    assert S.parse_levers("set4x")[0].rows == ("no_token", "oracle", "mil")
    assert S.parse_levers("set4x:oracle,set4x:mil")[0].rows == ("no_token", "oracle", "mil")
    assert S.parse_levers("set4x:no_token+oracle,set4x:mil")[0].rows == (
        "no_token",
        "oracle",
        "mil",
    )
    assert S.Lever.from_dict(combo.to_dict()) == combo


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (
            "lr1000",
            f"unknown 'lr1000'; expected {re.escape(str(list(S.ATOMS)))}",
        ),
        ("lr10+lr100", "sets \\['risk_lr_scale'\\] a second time"),
        ("lr10:pilot", "Lever.rows: expected distinct names"),
        ("lr10:no_token", "only a set, frame, epoch, reseed or pretok lever"),
        ("lr10:mil,lr10:mil", "asked twice"),
        ("", "at least one"),
    ],
)
def test_parse_levers_refuses_with_clear_errors(spec, match):
    with pytest.raises(ValueError, match=match):
        S.parse_levers(spec)


def test_lever_validation():
    with pytest.raises(ValueError, match="changes nothing"):
        S.Lever(name="paper")
    with pytest.raises(ValueError, match="its own no_token row"):
        S.Lever(name="set4x", set_scale=4, rows=("mil",))
    with pytest.raises(ValueError, match="risk_input"):
        S.Lever(name="x", risk_input="odds")
    with pytest.raises(ValueError, match="unknown"):
        S.Lever.from_dict({"name": "lr10", "risk_lr_scale": 10.0, "colour": 1})


def _record(route: str, seed: int, ds: float, collisions: int = 0) -> dict:
    infractions = [{"type": "vehicle"}] * collisions
    return {
        "route": route,
        "seed": seed,
        "km": 0.2,
        "route_completion": ds,
        "infractions": infractions,
        "infraction_penalty": 1.0,
        "driving_score": ds,
    }


def _rows(shift: dict[str, float], routes=4, seeds=2) -> dict[str, list[dict]]:
    """Rows of fake records: DS = 40 + 5 * route + seed + shift[row] * (route + 1)."""
    return {
        row: [
            _record(f"r{r}", s, 40.0 + 5 * r + s + d * (r + 1))
            for r in range(routes)
            for s in range(seeds)
        ]
        for row, d in shift.items()
    }


def _fake_run(root: Path) -> Path:
    """A finished TF++ run dir, as `measure_levers` reads it: a tiny pretrained checkpoint and
    VLAAD-MIL scorer, a tiny fine-tuning set with its oracle risk, results.json and stages.json."""
    TFPPStylePolicy(CFG, seed=0).save_pretrained(root / "policies" / "pretrained")
    VLAADScorer(ScorerConfig.tiny(), seed=0).save_pretrained(root / "scorers" / "vlaad_mil")
    data = _data(n=24)
    data.arrays["oracle_risk"] = np.linspace(0.0, 1.0, 24).astype(np.float32)
    data = data.with_column("target_point", np.tile([[20.0, 0.0]], (24, 1)))  # (frame levers')
    data.save(root / "policy_data" / "finetune.safetensors")
    data.save(root / "policy_data" / "demos.safetensors")  # (a frame lever pretrains on it)
    routes = [
        Route("highway", 3, 9_000_000 + i, 18.0).to_dict() for i in range(3)
    ]  # the run's routes
    names = [r["name"] for r in routes]
    rows = {
        row: [_record(n, s, 50.0 + k) for n in names for s in (0, 1)]
        for k, row in enumerate(("finetune_no_token", "finetune_vlaad_mil", "finetune_oracle"))
    }
    results = {
        "format": "vlaad-closedloop-results",
        "policy": "tfpp",
        "preset": "smoke",
        "rows": rows,
        "routes": routes,
        "seeds": [0, 1],
        "config": {
            "train_configs": ["highway/v0"],
            "held_out_configs": ["highway/v3"],
            "frame_size": 32,
            "seed": 0,
            "rollout": RolloutConfig(frame_size=32).to_dict(),
        },
    }
    (root / "results.json").write_text(json.dumps(results))
    stages = {"_preset": PRESETS["smoke"].to_dict()}
    stages.update(
        {s: {"seconds": 0.0, "info": {}} for s in ("pretrain", "finetune_data", "evaluate")}
    )
    (root / "stages.json").write_text(json.dumps(stages))
    return root


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_measure_levers_changes_only_what_the_lever_names(tmp_path, monkeypatch):
    run = _fake_run(tmp_path / "run")
    before = _tree(run)
    seen: dict[str, object] = {}

    def fake_evaluate(factories, routes, seeds, rollout, *, executor, progress):
        ((name, factory),) = factories.items()
        seen[name] = factory
        assert [r.name for r in routes] == [
            r["name"] for r in json.loads((run / "results.json").read_text())["routes"]
        ]
        assert list(seeds) == [0, 1] and rollout.frame_size == 32
        bonus = 3.0 if name.startswith("lr100") else -1.0
        return {
            name: [
                _record(r.name, s, 52.0 + bonus * (i + 1))
                for i, r in enumerate(routes)
                for s in seeds
            ]
        }

    monkeypatch.setattr(L, "evaluate", fake_evaluate)
    lines: list[str] = []
    out = tmp_path / "out"

    def measure(spec, where=out):
        levers = S.parse_levers(spec) if isinstance(spec, str) else spec
        return L.measure_levers(
            run, where, levers, workers=1, executor=object(), progress=False, log=lines.append
        )

    res = measure("lr100:oracle,logit:oracle")
    assert _tree(run) == before  # the run's own rows and checkpoints are untouched
    lr, logit = res["cells"]["lr100/finetune_oracle"], res["cells"]["logit/finetune_oracle"]
    for meta in (lr, logit):  # same states, order, seed and steps as the paper's recipe
        ft = meta["finetune"]
        assert (ft["rows"], ft["steps"], ft["expected_steps"], ft["epochs"]) == (24, 5, 5, 5)
        assert meta["control"] == "paper/finetune_no_token"
        assert meta["data"] == "run"
    paper = BCConfig(lr=PRESETS["smoke"].finetune_lr).to_dict()  # the paper recipe, as run
    assert lr["finetune"]["train_config"] == {**paper, "risk_lr_scale": 100.0}
    assert logit["finetune"]["train_config"] == paper
    assert (
        lr["finetune"]["risk_movement"]["max_abs"] > logit["finetune"]["risk_movement"]["max_abs"]
    )
    assert (
        from_pretrained(out / "policies" / "logit" / "finetune_oracle").risk_injection_settings[
            "risk_input"
        ]
        == "logit"
    )
    factory = seen["lr100/finetune_oracle"]
    assert isinstance(factory, SwappedTokenAgentFactory) and factory.source == "oracle"
    assert factory.policy_dir == str((out / "policies" / "lr100" / "finetune_oracle").resolve())
    assert [n for n in res["rows"] if n.startswith("paper/")] == [  # the table's order
        "paper/finetune_no_token",
        "paper/finetune_vlaad_mil",
        "paper/finetune_oracle",
    ]
    assert set(res["rows"]) == {
        "paper/finetune_no_token",
        "paper/finetune_vlaad_mil",
        "paper/finetune_oracle",
        "lr100/finetune_oracle",
        "logit/finetune_oracle",
    }
    saved = json.loads((out / "levers.json").read_text())
    assert saved["format"] == R.FORMAT and saved["seed"] == 0 and saved["versions"]
    assert (out / "levers.md").read_text().strip() == R.lever_table(saved)
    # resumable: a second call runs nothing again and adds its new cells after the old ones
    lines.clear()
    again = measure("lr10:oracle")
    assert list(again["cells"]) == [
        "lr100/finetune_oracle",
        "logit/finetune_oracle",
        "lr10/finetune_oracle",
    ]
    ran = [ln for ln in lines if ln.endswith("running")]
    assert ran == [
        "[finetune lr10/finetune_oracle] running",
        "[evaluate lr10/finetune_oracle] running",
    ]
    assert again["rows"]["lr100/finetune_oracle"] == res["rows"]["lr100/finetune_oracle"]
    # a cell an earlier call left unfinished is neither run by a later call nor reported
    state = json.loads((out / "stages.json").read_text())
    del state["evaluate logit/finetune_oracle"]
    (out / "stages.json").write_text(json.dumps(state))
    lines.clear()
    third = measure("lr10:oracle")
    assert list(third["cells"]) == ["lr100/finetune_oracle", "lr10/finetune_oracle"]
    assert not [ln for ln in lines if ln.endswith("running")]
    with pytest.raises(ValueError, match="recorded as"):
        measure([S.Lever(name="lr10", risk_lr_scale=5.0)])
    with pytest.raises(ValueError, match="must not be the --run"):
        measure("lr10:oracle", where=run)
    published = R.publish_levers(
        {**saved, "rows": {k: [{**r, "risk": [0.1]} for r in v] for k, v in saved["rows"].items()}},
        tmp_path / "pub.json",
    )
    assert "risk" not in json.loads(published.read_text())["rows"]["lr100/finetune_oracle"][0]
    # an epoch lever: the same states, order and seed, 4 x the steps, its own no-token control
    epochs = measure("ep4x:oracle", where=tmp_path / "out_ep")
    assert _tree(run) == before
    for row in ("no_token", "oracle"):
        meta = epochs["cells"][f"ep4x/{S.LEVER_ROWS[row][0]}"]
        ft = meta["finetune"]
        assert (ft["rows"], ft["steps"], ft["expected_steps"], ft["epochs"]) == (24, 20, 20, 20)
        assert meta["data"] == "run"
    assert epochs["cells"]["ep4x/finetune_oracle"]["control"] == "ep4x/finetune_no_token"
    assert (tmp_path / "out_ep" / "policies" / "ep4x" / "finetune_no_token").is_dir()
    # a reseed lever: the same states and steps, another order (its train config's seed)
    drawn = measure("reseed1:oracle", where=tmp_path / "out_reseed")
    for row in ("finetune_no_token", "finetune_oracle"):
        ft = drawn["cells"][f"reseed1/{row}"]["finetune"]
        assert (ft["rows"], ft["steps"], ft["train_config"]["seed"]) == (24, 5, 1)
    assert lr["finetune"]["train_config"]["seed"] == 0


def test_lever_table_comes_from_the_paired_records():
    rows = _rows(
        {"paper/finetune_no_token": 0.0, "lr100/finetune_oracle": 2.0, "paper/finetune_oracle": 1.0}
    )
    rows["lr100/finetune_oracle"][0]["infractions"] = [{"type": "vehicle"}]
    cells = {
        "lr100/finetune_oracle": {
            "lever": "lr100",
            "row": "oracle",
            "control": "paper/finetune_no_token",
            "paper_row": "paper/finetune_oracle",
            "finetune": {"steps": 55, "risk_movement": {"max_abs": 0.25, "spread": 6.0}},
        }
    }
    results = {"rows": rows, "cells": cells, "routes": [{}] * 4, "seeds": [0, 1]}
    table = R.lever_table(results)
    # by hand: route r differs by 2 * (r + 1) -> mean +5.00; all 4 positive -> exact p = 1/16
    ma = route_means(rows["lr100/finetune_oracle"])
    mb = route_means(rows["paper/finetune_no_token"])
    test = wilcoxon_greater([ma[r] for r in ma], [mb[r] for r in ma])
    assert test["mean_diff"] == pytest.approx(5.0) and test["p"] == pytest.approx(1 / 16)
    lo, hi = test["ci95"]
    line = next(ln for ln in table.splitlines() if ln.startswith("| lr100 | oracle |"))
    assert f"| +5.00 [{lo:+.2f}, {hi:+.2f}] | 0.062 |" in line
    assert "| +2.50 (0.062) |" in line  # vs the paper recipe's oracle row
    assert "| 55 | 0.25 / 6 |" in line
    assert "| 0.625 |" in line  # Col/km: 1 collision over 8 episodes x 0.2 km
    # pairing is by route, not by record order
    shuffled = {**results, "rows": {k: v[::-1] for k, v in rows.items()}}
    assert R.lever_table(shuffled) == table
    comps = R.comparisons(rows, cells)
    assert [(c["a"], c["b"], c["kind"]) for c in comps] == [
        ("lr100/finetune_oracle", "paper/finetune_no_token", "vs no-token"),
        ("lr100/finetune_oracle", "paper/finetune_oracle", "vs paper recipe"),
    ]
    assert comps[0]["p"] == test["p"] and comps[0]["ci95"] == test["ci95"]


def test_vlaad_levers_cli_errors(tmp_path, capsys):
    assert (
        main(["levers", "--run", str(tmp_path), "--out", str(tmp_path / "o"), "--levers", "lr7"])
        == 2
    )
    assert "unknown 'lr7'" in capsys.readouterr().err
    assert (
        main(["levers", "--run", str(tmp_path), "--out", str(tmp_path / "o"), "--levers", "lr10"])
        == 2
    )
    assert "not a finished vlaad demo run" in capsys.readouterr().err


def test_risk_movement_is_zero_at_injection_and_reads_the_risk_input(tmp_path):
    for risk_input in RISK_INPUTS:
        policy = inject_risk(TFPPStylePolicy(CFG, seed=0), risk_input=risk_input)
        assert risk_movement(policy) == {"max_abs": 0.0, "out_norm": 0.0, "spread": 0.0}
        with torch.no_grad():
            policy.risk_encoder[2].bias += 0.5  # moves Δ, not Δ(1) - Δ(0)
            policy.risk_encoder[2].weight[0, :] = 1.0
        moved = risk_movement(policy)
        assert moved["max_abs"] == pytest.approx(1.0)
        assert moved["spread"] > 0.0
        policy.save_pretrained(tmp_path / risk_input)
        assert TFPPRecipe().risk_movement(tmp_path / risk_input) == moved
    TFPPStylePolicy(CFG, seed=0).save_pretrained(tmp_path / "plain")
    assert TFPPRecipe().risk_movement(tmp_path / "plain") is None
    with pytest.raises(ValueError, match="no risk input"):
        risk_movement(TFPPStylePolicy(CFG, seed=0))


def _traced_evaluate(seen: dict, base: float = 50.0):
    """A fake `evaluate`: records every row's factory and routes; each episode gets its own
    reset seed and risk trace (the placebo's donors)."""

    def fake(factories, routes, seeds, rollout, *, executor, progress):
        ((name, factory),) = factories.items()
        seen[name] = (factory, [r.name for r in routes])
        return {
            name: [
                {
                    **_record(r.name, s, base + i),
                    "episode_seed": 10 * r.seed + s,
                    "risk": [round(base / 100 + 0.01 * i + 0.001 * s, 6)] * 3,
                }
                for i, r in enumerate(routes)
                for s in seeds
            ]
        }

    return fake


def _placebo_traces(factory) -> dict:
    assert isinstance(factory, SwappedTokenAgentFactory) and factory.source == "placebo"
    return json.loads(Path(factory.traces).read_text())


def _deranged(traces: dict, donors: list[dict]) -> bool:
    own = {str(r["episode_seed"]): r["risk"] for r in donors}
    return set(traces) == set(own) and all(traces[k] != own[k] for k in own)


def test_placebo_cell_replays_the_runs_mil_traces_deranged(tmp_path, monkeypatch):
    run_dir = _fake_run(tmp_path / "run")
    results = json.loads((run_dir / "results.json").read_text())
    for i, rec in enumerate(results["rows"]["finetune_vlaad_mil"]):
        rec.update(episode_seed=100 + i, risk=[0.01 * i] * 3)
    (run_dir / "results.json").write_text(json.dumps(results))
    seen: dict = {}
    monkeypatch.setattr(L, "evaluate", _traced_evaluate(seen))
    (lever,) = S.parse_levers("lr100:placebo")
    L.measure_levers(
        run_dir, tmp_path / "out", [lever], executor=object(), progress=False, log=[].append
    )
    assert list(seen) == ["lr100/finetune_placebo"]  # the run's rows are not evaluated again
    factory, routes = seen["lr100/finetune_placebo"]
    assert routes == [r["name"] for r in results["routes"]]
    assert _deranged(_placebo_traces(factory), results["rows"]["finetune_vlaad_mil"])


def test_fresh_routes_evaluate_the_reference_rows_there_first(tmp_path, monkeypatch):
    run_dir = _fake_run(tmp_path / "run")
    run_results = json.loads((run_dir / "results.json").read_text())
    seen: dict = {}
    monkeypatch.setattr(L, "evaluate", _traced_evaluate(seen))
    out = tmp_path / "fresh"

    def measure(spec, fresh, where=out):
        return L.measure_levers(
            run_dir,
            where,
            S.parse_levers(spec),
            executor=object(),
            progress=False,
            log=[].append,
            fresh_routes=fresh,
        )

    res = measure("lr100:placebo+mil", 7_000_000)
    fresh = make_routes(["highway/v3"], PRESETS["smoke"].n_routes, seed_base=7_000_000)
    names = [r.name for r in fresh]
    assert not set(names) & {r["name"] for r in run_results["routes"]}
    assert [r["name"] for r in res["routes"]] == names and res["fresh_routes"] == 7_000_000
    # the run's rows first (its VLAAD-MIL row first: the placebo's donor), then the cells
    assert list(seen) == [
        "paper/finetune_vlaad_mil",
        "paper/finetune_no_token",
        "paper/finetune_oracle",
        "lr100/finetune_placebo",
        "lr100/finetune_vlaad_mil",
    ]
    assert all(routes == names for _, routes in seen.values())
    assert seen["paper/finetune_no_token"][0].policy_dir == str(
        (run_dir / "policies" / "finetune_no_token").resolve()
    )
    assert seen["paper/finetune_oracle"][0].source == "oracle"
    donors = res["rows"]["paper/finetune_vlaad_mil"]  # the fresh routes' MIL records
    assert [n for n in res["rows"] if n.startswith("paper/")] == [  # the table's order
        "paper/finetune_no_token",
        "paper/finetune_vlaad_mil",
        "paper/finetune_oracle",
    ]
    assert {r["route"] for r in donors} == set(names)
    assert _deranged(_placebo_traces(seen["lr100/finetune_placebo"][0]), donors)
    assert {c["b"] for c in res["comparisons"]} >= {"paper/finetune_no_token"}
    assert "Fresh routes, seeded from 7000000" in R.lever_table(res)
    assert "Fresh routes" not in R.lever_table({**res, "fresh_routes": None})
    # resumable, and the routes are part of the directory: other routes need another --out
    seen.clear()
    again = measure("lr100:placebo", 7_000_000)
    assert not seen and again["rows"] == res["rows"]
    with pytest.raises(ValueError, match="other routes"):
        measure("lr100:placebo", 8_000_000)
    with pytest.raises(ValueError, match="other routes"):
        measure("lr100:placebo", None)
    with pytest.raises(ValueError, match="fresh_routes"):
        measure("lr100:placebo", -1, where=tmp_path / "bad")
    # a lever directory of the run's routes (from before fresh routes existed) is not reused
    old = tmp_path / "old"
    measure("lr100:mil", None, where=old)
    state = json.loads((old / "stages.json").read_text())
    del state["_fresh_routes"]
    (old / "stages.json").write_text(json.dumps(state))
    with pytest.raises(ValueError, match="other routes"):
        measure("lr100:mil", 7_000_000, where=old)


def test_set_lever_context_scales_only_the_set_and_keeps_the_runs_checkpoint(tmp_path):
    run = L._Run.load(_fake_run(tmp_path / "run"))
    out = RunDir(tmp_path / "out", run.preset, [], None, [].append)
    (lr,) = S.parse_levers("lr10:mil")
    (big,) = S.parse_levers("set4x")
    small, large = (L._context(run, out, lv, None, False, [].append) for lv in (lr, big))
    p = run.preset
    assert (large.preset.finetune_demo_episodes, large.preset.dagger_episodes) == (
        4 * p.finetune_demo_episodes,
        4 * p.dagger_episodes,
    )
    changed = {k for k, v in large.preset.to_dict().items() if p.to_dict()[k] != v}
    assert changed == {"finetune_demo_episodes", "dagger_episodes"}
    assert {k for k, v in small.preset.to_dict().items() if p.to_dict()[k] != v} == {
        "risk_lr_scale"
    }
    assert small.data_dir == run.root / "policy_data"  # the run's set, read only
    assert large.data_dir == out.root / "data" / "set4x"
    (dagger,) = S.parse_levers("dagger8x:mil")
    assert dagger.rows == ("no_token", "mil") and dagger.control() == "dagger8x/finetune_no_token"
    failing = L._context(run, out, dagger, None, False, [].append)
    assert {k for k, v in failing.preset.to_dict().items() if p.to_dict()[k] != v} == {
        "dagger_episodes"
    }
    assert failing.preset.dagger_episodes == 8 * p.dagger_episodes
    assert failing.data_dir == out.root / "data" / "dagger8x"
    (both,) = S.parse_levers("set4x+dagger8x")
    assert both.data_name == "set4x+dagger8x"
    both_ctx = L._context(run, out, both, None, False, [].append)
    assert both_ctx.preset.dagger_episodes == 32 * p.dagger_episodes
    assert both_ctx.preset.finetune_demo_episodes == 4 * p.finetune_demo_episodes
    assert small.policy_dirs["baseline"] == large.policy_dirs["baseline"]
    assert small.policy_dirs["baseline"] == run.root / "policies" / "pretrained"
    assert large.policy_dirs["finetune_no_token"] == out.root / "policies" / "set4x" / (
        "finetune_no_token"
    )
    assert small.seed == large.seed == 0
    # selfdagger's sets are per row (`_run_cell`); with dagger8x each has 8 x the DAgger episodes
    (own,) = S.parse_levers("pretok+selfdagger+dagger8x:mil")
    assert own.sets_each and not own.own_set and own.rows == ("no_token", "mil")
    own_ctx = L._context(run, out, own, None, False, [].append)
    assert own_ctx.preset.dagger_episodes == 8 * p.dagger_episodes
    (long,) = S.parse_levers("daggerlen4x:mil")  # a set lever: its DAgger episodes 4 x as long
    assert long.own_set and long.data_name == "daggerlen4x" and long.rows == ("no_token", "mil")
    long_ctx = L._context(run, out, long, None, False, [].append)
    assert {k for k, v in long_ctx.preset.to_dict().items() if p.to_dict()[k] != v} == {
        "dagger_seconds"
    }
    assert long_ctx.preset.dagger_seconds == 4 * p.dagger_seconds
    assert long_ctx.data_dir == out.root / "data" / "daggerlen4x"


def test_epoch_lever_scales_only_the_epochs_and_brings_its_own_control(tmp_path):
    run = L._Run.load(_fake_run(tmp_path / "run"))
    out = RunDir(tmp_path / "out", run.preset, [], None, [].append)
    (ep,) = S.parse_levers("ep4x:mil")
    assert ep.rows == ("no_token", "mil") and ep.control() == "ep4x/finetune_no_token"
    assert ep.own_control and not ep.own_set and not ep.pretrains and ep.data_name == "run"
    ctx = L._context(run, out, ep, None, False, [].append)
    p = run.preset
    assert {k for k, v in ctx.preset.to_dict().items() if p.to_dict()[k] != v} == {
        "finetune_epochs"
    }
    assert ctx.preset.finetune_epochs == 4 * p.finetune_epochs
    assert ctx.data_dir == run.root / "policy_data"  # the run's set, read only
    assert ctx.policy_dirs["baseline"] == run.root / "policies" / "pretrained"
    (both,) = S.parse_levers("set4x+ep4x")
    both_ctx = L._context(run, out, both, None, False, [].append)
    assert (both_ctx.preset.finetune_epochs, both.data_name) == (4 * p.finetune_epochs, "set4x")
    with pytest.raises(ValueError, match="its own no_token row"):
        S.Lever(name="ep4x", epoch_scale=4, rows=("mil",))
    (reseed,) = S.parse_levers("reseed1:mil")
    assert reseed.rows == ("no_token", "mil") and reseed.control() == "reseed1/finetune_no_token"
    reseed_ctx = L._context(run, out, reseed, None, False, [].append)
    assert {k for k, v in reseed_ctx.preset.to_dict().items() if p.to_dict()[k] != v} == {
        "finetune_seed_offset"
    }
    assert reseed_ctx.data_dir == run.root / "policy_data" and reseed_ctx.seed == 0


def _measure_flat(
    monkeypatch, run: Path, out: Path, spec: str, lines: list, seen: dict, executor=None
) -> dict:
    """`measure_levers` of ``spec`` with every row evaluated at DS 50 (its factory kept in
    ``seen``), in one process, logging to ``lines``."""

    def fake_evaluate(factories, routes, seeds, rollout, *, executor, progress):
        ((name, factory),) = factories.items()
        seen[name] = factory
        return {name: [_record(r.name, s, 50.0) for r in routes for s in seeds]}

    monkeypatch.setattr(L, "evaluate", fake_evaluate)
    return L.measure_levers(
        run,
        out,
        S.parse_levers(spec),
        workers=1,
        executor=executor if executor is not None else object(),
        progress=False,
        log=lines.append,
    )


def test_frame_lever_pretrains_its_own_checkpoint_on_the_runs_demonstrations(tmp_path, monkeypatch):
    run = _fake_run(tmp_path / "run")
    results = json.loads((run / "results.json").read_text())
    names = [r["name"] for r in results["routes"]]
    results["rows"]["baseline"] = [_record(n, s, 45.0) for n in names for s in (0, 1)]
    (run / "results.json").write_text(json.dumps(results))
    before = _tree(run)
    seen: dict[str, object] = {}

    lines: list[str] = []
    res = _measure_flat(monkeypatch, run, tmp_path / "out", "frames2:oracle", lines, seen)
    assert _tree(run) == before
    own = tmp_path / "out" / "policies" / "frames2"
    pretrained = TFPPStylePolicy.from_pretrained(own / "baseline")
    assert pretrained.config.frame_history == 2
    assert from_pretrained(own / "finetune_oracle").config.frame_history == 2
    assert seen["frames2/baseline"].policy_dir == str((own / "baseline").resolve())
    cells = res["cells"]
    assert list(cells) == [
        "frames2/baseline",
        "frames2/finetune_no_token",
        "frames2/finetune_oracle",
    ]
    steps = PRESETS["smoke"].pretrain_epochs * 1  # 24 demo rows in one batch of 32
    assert cells["frames2/baseline"]["finetune"]["steps"] == steps
    assert cells["frames2/finetune_oracle"]["control"] == "frames2/finetune_no_token"
    kinds = {(c["a"], c["b"]) for c in res["comparisons"]}
    assert ("frames2/baseline", "paper/baseline") in kinds  # the frames' own effect
    assert ("frames2/finetune_no_token", "paper/finetune_no_token") in kinds
    assert ("frames2/finetune_oracle", "frames2/finetune_no_token") in kinds
    assert "[pretrain frames2] running" in lines
    table = R.lever_table(res)
    assert "| paper | baseline |" in table
    line = next(ln for ln in table.splitlines() if ln.startswith("| frames2 | baseline |"))
    assert "| (its own checkpoint) |" in line and f"| {steps} | — |" in line


def _lever_file(seed: int, shift: float) -> dict:
    """A lever file of one pipeline seed: the paper's no-token row and one frames2 cell."""
    rows = _rows({"paper/finetune_no_token": 0.0, "frames2/finetune_vlaad_mil": shift})
    cells = {
        "frames2/finetune_vlaad_mil": {
            "lever": "frames2",
            "row": "mil",
            "control": "paper/finetune_no_token",
            "paper_row": "paper/finetune_vlaad_mil",
            "finetune": {"steps": 55},
        }
    }
    routes = [{"name": f"r{r}"} for r in range(4)]
    return {
        "format": R.FORMAT,
        "policy": "tfpp",
        "preset": "quick",
        "seed": seed,
        "seeds": [0, 1],
        "routes": routes,
        "rows": rows,
        "cells": cells,
    }


def test_pooled_levers_pair_within_a_seed_and_never_across():
    runs = [_lever_file(0, 1.0), _lever_file(1, -1.0)]
    pooled = lever_seeds.pool(runs)
    assert pooled["pipeline_seeds"] == [0, 1] and len(pooled["routes"]) == 8
    mil = pooled["rows"]["frames2/finetune_vlaad_mil"]
    assert {r["route"] for r in mil} == {f"s{s}:r{r}" for s in (0, 1) for r in range(4)}
    # seed 0 gains (r + 1), seed 1 loses (r + 1): paired within seeds, the mean is 0
    test = R.compare(pooled["rows"], "frames2/finetune_vlaad_mil", "paper/finetune_no_token")
    assert test["n"] == 8 and test["mean_diff"] == pytest.approx(0.0)
    table = R.lever_table(pooled)
    assert "Pipeline seeds 0, 1 pooled: 8 (pipeline seed, route) pairs x 2 seeds" in table
    assert "| frames2 | mil |" in table
    with pytest.raises(ValueError, match="at least two pipeline seeds"):
        lever_seeds.pool(runs[:1])
    with pytest.raises(ValueError, match="one run per pipeline seed"):
        lever_seeds.pool([runs[0], _lever_file(0, 2.0)])
    other = {**runs[1], "seeds": [0]}
    with pytest.raises(ValueError, match=r"seeds \[0\] differs"):
        lever_seeds.pool([runs[0], other])
    moved = {**runs[1], "routes": [{**r, "name": "x" + r["name"]} for r in runs[1]["routes"]]}
    with pytest.raises(ValueError, match="evaluation routes differ"):
        lever_seeds.pool([runs[0], moved])
    with pytest.raises(ValueError, match="share no lever cell"):
        lever_seeds.pool([runs[0], {**runs[1], "cells": {}}])
    with pytest.raises(ValueError, match="not 'vlaad-lever-results' files"):
        lever_seeds.pool([runs[0], {**runs[1], "format": "x"}])
    with pytest.raises(ValueError, match=r"other route sets \(--fresh-routes \[None, 9\]\)"):
        lever_seeds.pool([runs[0], {**runs[1], "fresh_routes": 9}])
    fresh = lever_seeds.pool([{**run, "fresh_routes": 9} for run in runs])
    assert R.lever_table(fresh).splitlines()[-1].startswith("Fresh routes, seeded from 9 over")


def _reseed_file(seed: int, mil: dict[str, float]) -> dict:
    """A lever file of one pipeline seed with the paper's no-token, MIL and placebo rows and a
    reseed1 lever's; ``mil``: the MIL rows' shift per draw (the placebo's is 0)."""
    names = {"paper": "paper", "reseed1": "reseed1"}
    shifts = {}
    for draw in names:
        shifts |= {
            f"{draw}/finetune_no_token": 0.0,
            f"{draw}/finetune_vlaad_mil": mil[draw],
            f"{draw}/finetune_placebo": 0.0,
        }
    cells = {
        f"reseed1/{row}": {
            "lever": "reseed1",
            "row": kind,
            "control": "reseed1/finetune_no_token",
            "paper_row": f"paper/{row}",
        }
        for kind, row in (
            ("no_token", "finetune_no_token"),
            ("mil", "finetune_vlaad_mil"),
            ("placebo", "finetune_placebo"),
        )
    }
    return {**_lever_file(seed, 0.0), "rows": _rows(shifts), "cells": cells}


def test_orders_pool_the_paper_recipe_over_its_reseeds_and_pair_within_a_draw():
    runs = [
        _reseed_file(0, {"paper": 1.0, "reseed1": -1.0}),
        _reseed_file(1, {"paper": 3.0, "reseed1": 1.0}),
    ]
    drawn = lever_seeds.recompute(runs, ["reseed1"])
    assert list(drawn["cells"]) == [
        "orders/finetune_no_token",
        "orders/finetune_vlaad_mil",
        "orders/finetune_placebo",
    ]
    mil = drawn["rows"]["orders/finetune_vlaad_mil"]
    units = {f"o{o}:s{s}:r{r}" for o in (0, 1) for s in (0, 1) for r in range(4)}
    assert {r["route"] for r in mil} == units and drawn["orders"] == [0, 1]
    # within each draw MIL gains shift * (route + 1): mean over draws (1 - 1 + 3 + 1) / 4 * 2.5
    test = R.compare(drawn["rows"], "orders/finetune_vlaad_mil", "orders/finetune_no_token")
    assert test["n"] == 16 and test["mean_diff"] == pytest.approx(2.5)
    table = R.lever_table(drawn)
    assert "| orders | mil |" in table and "| paper |" not in table
    assert "orders 0, 1 (seed offsets) x pipeline seeds 0, 1, 4 draws of the fine-tune: 16" in table
    assert "finetune_vlaad_mil > finetune_placebo: ΔDS +2.50" in table
    per_draw = "o0:s0 +2.50, o0:s1 +7.50, o1:s0 -2.50, o1:s1 +2.50 (SD 4.08)"
    assert f"finetune_vlaad_mil - finetune_no_token per draw: {per_draw}" in table
    assert lever_seeds.recompute(runs) == lever_seeds.pool(runs)  # no orders: the pooled cells
    with pytest.raises(ValueError, match="'set4x' is not a reseed lever"):
        lever_seeds.orders(drawn, ["set4x"])
    with pytest.raises(ValueError, match="at least one reseed lever"):
        lever_seeds.orders(drawn, [])
    with pytest.raises(ValueError, match=r"no finetune_no_token row for \['reseed2'\]"):
        lever_seeds.orders(lever_seeds.pool(runs), ["reseed1", "reseed2"])


def test_a_lever_dir_keeps_its_cells_when_only_the_runs_diagnosis_rows_change(tmp_path):
    """`vlaad demo --rows ...` on the run after its levers: the cells stay cached; another route
    count forgets their evaluations (not their checkpoints)."""
    from vlaad_plugin.pipeline.rundir import RunDir

    preset = PRESETS["smoke"]
    stages = [
        "evaluate paper/baseline",
        "finetune x/finetune_no_token",
        "evaluate x/finetune_no_token",
    ]
    out = RunDir(tmp_path, preset, stages, None, lambda line: None)
    for stage in stages:
        out.stage(stage, dict)
    logs: list[str] = []
    rows = preset.replace(rows=("finetune_oracle", "finetune_placebo"))
    again = RunDir(tmp_path, rows, stages, None, logs.append)
    assert all(again.done(s) for s in stages)
    assert logs == [
        "evaluation settings changed (['rows']): re-running nothing (no stage reads them)"
    ]
    moved = RunDir(tmp_path, rows.replace(n_routes=preset.n_routes + 1), stages, None, logs.append)
    assert [s for s in stages if moved.done(s)] == ["finetune x/finetune_no_token"]
    assert logs[-1] == "evaluation settings changed (['n_routes']): re-running every evaluation"


@settings(max_examples=25, deadline=None)
@given(
    b=st.integers(1, 6),
    seed=st.integers(0, 2**16),
    raw=st.lists(st.floats(0.0, 5.0), min_size=6, max_size=6),
)
def test_weighted_loss_is_the_plain_loss_at_equal_weights_and_ignores_zero_weighted_rows(
    b, seed, raw
):
    policy = TFPPStylePolicy(CFG, seed=0).eval()
    g = torch.Generator().manual_seed(seed)
    image, speed, command = _inputs(b, seed)
    with torch.no_grad():
        out = policy(image, speed, command)
    target = torch.randn(out.waypoints.shape, generator=g)
    cls = torch.randint(0, len(CFG.speed_classes), (b,), generator=g)
    plain, _ = policy.loss(out, target, cls)
    ones, _ = policy.loss(out, target, cls, torch.ones(b))
    torch.testing.assert_close(ones, plain, atol=1e-5, rtol=1e-5)
    w = torch.tensor(raw[:b])
    w[0] = 0.0  # the first row weighs nothing: changing its targets changes nothing
    moved = target.clone()
    moved[0] += 10.0
    other = cls.clone()
    other[0] = (cls[0] + 1) % len(CFG.speed_classes)
    a, _ = policy.loss(out, target, cls, w)
    c, _ = policy.loss(out, moved, other, w)
    torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="sample_weight must be"):
        policy.loss(out, target, cls, torch.ones(b + 1))


def test_risk_weight_weights_rows_by_their_risk_and_only_risk_rows():
    risk = np.array([0.0, 0.0, 1.0, 0.5], dtype=np.float32)
    w = risk_sample_weight(risk, 9.0)
    np.testing.assert_allclose(w.mean(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(w / w[0], [1.0, 1.0, 10.0, 5.5], rtol=1e-6)
    hist = np.stack([risk[::-1], risk], axis=1)  # (N, 2): the current (last) value counts
    np.testing.assert_array_equal(risk_sample_weight(hist, 9.0), w)
    np.testing.assert_array_equal(risk_sample_weight(risk, 0.0), np.ones(4, np.float32))
    for bad in (-1.0, float("nan"), True, "9"):
        with pytest.raises(ValueError, match="strength"):
            risk_sample_weight(risk, bad)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        risk_sample_weight(np.array([0.2, 1.5]), 9.0)
    pretrained = TFPPStylePolicy(CFG, seed=0)
    data = _data()
    risk = np.linspace(0, 1, len(data)).astype(np.float32)
    kw = {"epochs": 1, "log": None, "config": BCConfig(batch_size=4)}
    paper, _ = finetune(pretrained, data, risk=risk, **kw)
    weighted, result = finetune(pretrained, data, risk=risk, risk_weight=9.0, **kw)
    assert weighted.metadata["finetune"]["risk_weight"] == 9.0
    assert "risk_weight" not in paper.metadata["finetune"]
    moved = [
        not torch.equal(a, b)
        for a, b in zip(paper.state_dict().values(), weighted.state_dict().values(), strict=True)
    ]
    assert any(moved)  # another loss, other weights
    with pytest.raises(ValueError, match="give token= or risk="):
        finetune(pretrained, data, risk_weight=9.0, **kw)
    with pytest.raises(ValueError, match="one weight per row"):
        train_bc(TFPPStylePolicy(CFG), data, epochs=1, log=None, sample_weight=np.ones(3))
    with pytest.raises(ValueError, match="finite and >= 0"):
        train_bc(TFPPStylePolicy(CFG), data, epochs=1, log=None, sample_weight=np.zeros(12))
    (lever,) = S.parse_levers("wloss10:oracle+mil+placebo")
    assert lever.risk_weight == 9.0 and not lever.own_control
    assert lever.control() == "paper/finetune_no_token"
    with pytest.raises(ValueError, match="risk_weight=9.0"):
        check_paper_levers(PRESETS["smoke"].replace(risk_weight=9.0), "sb3")


def test_pretok_pretrains_each_row_with_its_own_risk_from_the_first_step(tmp_path, monkeypatch):
    run = _fake_run(tmp_path / "run")
    before = _tree(run)
    (lever,) = S.parse_levers("pretok:oracle+mil")
    assert lever.rows == ("no_token", "oracle", "mil") and lever.pretrains_each
    assert lever.control() == "pretok/finetune_no_token" and not lever.pretrains
    lines: list[str] = []
    res = _measure_flat(monkeypatch, run, tmp_path / "out", "pretok:oracle+mil", lines, {})
    assert _tree(run) == before
    own = tmp_path / "out" / "policies" / "pretok"
    plain = from_pretrained(own / "pretrained_no_token")
    oracle = from_pretrained(own / "pretrained_oracle")
    assert not is_risk_injected(plain) and is_risk_injected(oracle)
    assert is_risk_injected(from_pretrained(own / "finetune_oracle"))
    for policy in (plain, oracle):  # every row's pretraining drew the same dropout masks
        assert policy.metadata["pretrain"]["cross_attention_dropout"] == 0.0
    assert oracle.metadata["pretrain"]["with_risk"] and not plain.metadata["pretrain"]["with_risk"]
    # the oracle row's risk weights learned over pretraining's steps, not only the fine-tune's
    cell = res["cells"]["pretok/finetune_oracle"]
    steps = cell["pretrain"]["steps"] + cell["finetune"]["steps"]
    assert cell["finetune"]["risk_movement"]["max_abs"] > 0.5 * 3e-4 * cell["pretrain"]["steps"]
    assert steps > cell["finetune"]["steps"]
    assert "[pretrain pretok/finetune_vlaad_mil] running" in lines
    assert "[pretrain pretok/finetune_no_token] running" in lines
    with pytest.raises(ValueError, match="pretok pretrains with the paper's injection"):
        S.parse_levers("pretok+logit")
    with pytest.raises(ValueError, match="its own no_token row"):
        S.Lever(name="pretok", risk_pretrain=True, rows=("mil",))


def test_selfdagger_drives_each_rows_dagger_episodes_with_its_own_checkpoint_and_risk(
    tmp_path, monkeypatch
):
    run = _fake_run(tmp_path / "run")
    before = _tree(run)
    (lever,) = S.parse_levers("pretok+selfdagger:oracle+mil")
    assert lever.rows == ("no_token", "oracle", "mil") and lever.sets_each and not lever.own_set
    drivers: list = []  # the agent factory of every DAgger episode, in the order they ran
    real = demos.dagger_episode

    def recorded(task):
        drivers.append(task.agent)
        return real(task)  # a real highway-env episode, the real checkpoint and risk source

    monkeypatch.setattr(demos, "dagger_episode", recorded)
    spec, lines = "pretok+selfdagger:oracle+mil", []
    res = _measure_flat(monkeypatch, run, tmp_path / "out", spec, lines, {}, SerialExecutor())
    assert _tree(run) == before
    own = (tmp_path / "out" / "policies" / "pretok+selfdagger").resolve()
    mil = str((run / "scorers" / "vlaad_mil").resolve())
    plain = TFPPAgentFactory(str(own / "pretrained_no_token"))
    token = TFPPAgentFactory(str(own / "pretrained_mil"), mil)
    oracle = SwappedTokenAgentFactory(
        TFPPAgentFactory(str(own / "pretrained_oracle"), mil), "oracle"
    )
    assert drivers == [plain, oracle, token]  # each row's own checkpoint, with its own risk
    sets = {
        row: DrivingDataset.load(
            tmp_path / "out" / "data" / "pretok+selfdagger" / row / "finetune.safetensors"
        )
        for row in ("no_token", "oracle", "mil")
    }
    expert = [d["frames"][d["source"] == 0] for d in sets.values()]
    assert all(np.array_equal(expert[0], e) for e in expert[1:])  # the same expert episodes
    for row, data in sets.items():
        cell = res["cells"][lever.cell(row)]
        assert cell["data"]["policy_rows"] == int((data["source"] == 1).sum()) > 0
        assert cell["finetune"]["rows"] == len(data)
        assert f"[data {lever.cell(row)}] running" in lines
    # pretok's own cells in the same directory: each selfdagger cell is tested against its
    # pretok cell (the same pretrained checkpoint, the run's set instead of its own DAgger)
    both = _measure_flat(monkeypatch, run, tmp_path / "out", "pretok:oracle+mil", lines, {})
    vs_base = [
        (c["a"], c["b"])
        for c in both["comparisons"]
        if c["kind"] == "vs the lever without its last atom"
    ]
    assert vs_base == [
        (lever.cell(r), f"pretok/{lever.cell(r).partition('/')[2]}") for r in lever.rows
    ]
    with pytest.raises(TypeError, match="expected an agent factory with build"):
        demos.DaggerTask(str(own / "pretrained_mil"), demos.DemoTask("highway", 0, 1))
    with pytest.raises(ValueError, match="use pretok[+]selfdagger"):
        S.parse_levers("selfdagger")
    with pytest.raises(ValueError, match="selfdagger has no placebo row"):
        S.parse_levers("pretok+selfdagger:mil+placebo")
