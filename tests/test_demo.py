"""`vlaad demo`: the smoke preset end to end (tiny models), its outputs and their schema."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from golden.regenerate import golden_rows, mismatch

from vlaad_plugin import pipeline
from vlaad_plugin.closedloop import report as R

GOLDEN = Path(__file__).resolve().parent / "golden"


def assert_matches_golden(results: dict, policy: str) -> None:
    """Every per-episode record equals the committed golden smoke run of ``policy`` (floats to
    `golden.regenerate.FLOAT_REL_TOL`).

    Regenerate with ``./run python tests/golden/regenerate.py`` when a change is meant to alter
    the smoke results, and say why in the commit.
    """
    golden = json.loads((GOLDEN / f"smoke-{policy}.json").read_text())
    assert golden["policy"] == policy
    got = json.loads(json.dumps(golden_rows(results), sort_keys=True))
    assert got.keys() == golden["rows"].keys()
    for row, records in golden["rows"].items():
        diff = mismatch(got[row], records, row)
        assert diff is None, f"{policy}: per-episode records differ from golden at {diff}"


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo-smoke")
    lines: list[str] = []
    pipeline.run_pipeline(pipeline.PRESETS["smoke"], out, progress=False, log=lines.append)
    return out, lines


def test_smoke_writes_every_output_with_the_right_schema(smoke_run):
    out, lines = smoke_run
    for name in (
        "results.json",
        "results.md",
        "stages.json",
        "plots/ds_per_route.png",
        "plots/risk_traces.png",
        "plots/episode_risk.gif",
        "eval/records.json",
        "eval/risk_traces.json",
        "scorers/vlaad_mil/model.safetensors",
        "scorers/vlaad/model.safetensors",
        "policies/pretrained/model.safetensors",
        "policies/finetune_no_token/model.safetensors",
        "policies/finetune_vlaad/model.safetensors",
        "policies/finetune_vlaad_mil/model.safetensors",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    R.validate_results(results)
    preset = pipeline.PRESETS["smoke"]
    for row in R.ROWS:
        records = results["rows"][row]
        assert len(records) == preset.n_routes * preset.n_seeds
        for rec in records:
            assert 0.0 <= rec["route_completion"] <= 100.0
            assert rec["driving_score"] == pytest.approx(
                rec["route_completion"] * rec["infraction_penalty"]
            )
    again = R.recompute_summary(results)
    assert again["baseline"]["ds"] == pytest.approx(results["summary"]["baseline"]["ds"])
    pairs = {(t["a"], t["b"]) for t in results["wilcoxon"]}
    assert {
        ("finetune_vlaad_mil", "baseline"),
        ("finetune_vlaad_mil", "finetune_no_token"),
    } <= pairs
    assert results["seeds"] == list(range(preset.n_seeds))
    assert {"torch", "numpy", "highway-env", "scipy"} <= set(results["versions"])
    assert results["config"]["preset"]["name"] == "smoke"
    per_tick = results["timings"]["per_tick_ms"]
    assert per_tick["baseline"]["token"] == 0.0 < per_tick["finetune_vlaad_mil"]["token"]
    assert set(results["timings"]["stages_s"]) == set(pipeline.STAGES)
    assert_matches_golden(results, "tfpp")
    md = (out / "results.md").read_text()
    assert "Col/km" in md and f"{preset.n_routes} held-out routes" in md
    assert "fine-tuned 5 ep, w/ VLAAD-MIL" in md


def test_smoke_finetunes_every_row_for_five_epochs(smoke_run):
    out, _ = smoke_run
    stages = json.loads((out / "stages.json").read_text())
    ft = stages["finetune"]["info"]
    assert set(ft) == {"finetune_no_token", "finetune_vlaad", "finetune_vlaad_mil"}
    for row in ft.values():
        assert row["epochs"] == 5 and row["steps"] == row["expected_steps"] > 0
    from vlaad_plugin.adapters.tfpp import from_pretrained, is_risk_injected

    assert not is_risk_injected(from_pretrained(out / "policies/finetune_no_token"))
    assert is_risk_injected(from_pretrained(out / "policies/finetune_vlaad_mil"))


def test_report_command_publishes_the_smoke_run_and_prints_its_tables(smoke_run, tmp_path, capsys):
    from vlaad_plugin.cli import main
    from vlaad_plugin.closedloop import tables

    out, _ = smoke_run
    assert main(["report", str(out / "results.json"), "--write", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    published = json.loads((tmp_path / "tfpp-smoke.json").read_text())
    R.validate_results(published)
    assert printed == tables.readme_tables(published)
    assert tables.method_table(published) in printed
    assert "| VLAAD-MIL > w/o VLAAD | 2 (" in printed and "| exact |" in printed
    assert "Open loop: VLAAD-MIL AUC" in printed and "collision events" in printed
    results = json.loads((out / "results.json").read_text())
    assert published["rows"].keys() == results["rows"].keys()
    for row, records in published["rows"].items():
        assert all("risk" not in rec and "timing_ms" not in rec for rec in records)
        assert [r["driving_score"] for r in records] == [
            r["driving_score"] for r in results["rows"][row]
        ]
    assert published["wilcoxon"] == results["wilcoxon"] and published["ties"] == results["ties"]
    assert results["config"]["open_loop"]["vlaad_mil"]["split_counts"]["collision_events"] >= 1


def test_rerun_skips_finished_stages(smoke_run):
    out, _ = smoke_run
    before = (out / "eval/records.json").read_text()
    lines: list[str] = []
    pipeline.run_pipeline(pipeline.PRESETS["smoke"], out, progress=False, log=lines.append)
    assert all(any(f"[{s}] cached" in line for line in lines) for s in pipeline.STAGES)
    assert (out / "eval/records.json").read_text() == before
    with pytest.raises(ValueError, match="another preset"):
        pipeline.run_pipeline(pipeline.PRESETS["quick"], out, progress=False, log=lines.append)


def test_changing_only_the_evaluation_reruns_evaluate_and_report(smoke_run, tmp_path):
    import dataclasses
    import shutil

    src, _ = smoke_run
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    lines: list[str] = []
    more_seeds = dataclasses.replace(pipeline.PRESETS["smoke"], n_seeds=2)
    pipeline.run_pipeline(more_seeds, out, progress=False, log=lines.append)
    assert any("[finetune] cached" in line for line in lines)
    assert any("[evaluate] running" in line for line in lines)
    results = json.loads((out / "results.json").read_text())
    assert results["seeds"] == [0, 1]
    assert len(results["rows"]["baseline"]) == 2 * more_seeds.n_routes


def test_token_preset_still_runs(capsys):
    from vlaad_plugin.cli import main

    assert main(["demo", "--preset", "token", "--seconds", "1"]) == 0
    printed = capsys.readouterr().out
    assert "backbone_calls=" in printed and "RiskToken on highway-fast-v0" in printed


def test_sb3_policy_smoke_reuses_scorers_and_writes_the_same_table(smoke_run, tmp_path):
    import shutil

    src, _ = smoke_run
    out = tmp_path / "sb3"
    shutil.copytree(src, out)
    smoke = pipeline.PRESETS["smoke"]
    with pytest.raises(ValueError, match="--policy tfpp"):  # the TF++ policy stages are cached
        pipeline.run_pipeline(smoke, out, progress=False, log=[].append, policy="sb3")
    lines: list[str] = []
    pipeline.run_pipeline(smoke, out, progress=False, log=lines.append, redo="demos", policy="sb3")
    assert any("[scorers] cached" in line for line in lines)
    results = json.loads((out / "results.json").read_text())
    R.validate_results(results)
    assert results["policy"] == "sb3"
    assert_matches_golden(results, "sb3")
    for row in R.ROWS:
        assert len(results["rows"][row]) == smoke.n_routes * smoke.n_seeds
    assert results["timings"]["per_tick_ms"]["finetune_vlaad_mil"]["token"] > 0.0
    ft = json.loads((out / "stages.json").read_text())["finetune"]["info"]
    assert {r["epochs"] for r in ft.values()} == {5} and {r["lr"] for r in ft.values()} == {1e-4}
    assert 0.0 < ft["finetune_vlaad_mil"]["mean_risk"] < 1.0
    from gymnasium import spaces

    from vlaad_plugin.adapters.sb3 import from_pretrained

    base = out / "policies-sb3"
    assert not isinstance(
        from_pretrained(base / "finetune_no_token").observation_space, spaces.Dict
    )
    assert isinstance(from_pretrained(base / "finetune_vlaad_mil").observation_space, spaces.Dict)
    assert "sb3 policy" in (out / "results.md").read_text()
    assert (out / "plots/risk_traces.png").stat().st_size > 0


def test_lerobot_policy_smoke_trains_act_and_writes_the_same_table(smoke_run, tmp_path):
    import shutil

    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.modeling_act import ACTPolicy

    from vlaad_plugin.adapters import lerobot as adapter
    from vlaad_plugin.recipes.lerobot.agent import STATE_NAMES, ACTAgentFactory

    src, _ = smoke_run
    out = tmp_path / "lerobot"
    shutil.copytree(src, out)
    smoke = pipeline.PRESETS["smoke"]
    lines: list[str] = []
    pipeline.run_pipeline(
        smoke, out, progress=False, log=lines.append, redo="demos", policy="lerobot"
    )
    assert any("[scorers] cached" in line for line in lines)
    results = json.loads((out / "results.json").read_text())
    R.validate_results(results)
    assert results["policy"] == "lerobot"
    assert_matches_golden(results, "lerobot")
    for row in R.ROWS:
        assert len(results["rows"][row]) == smoke.n_routes * smoke.n_seeds
    assert results["timings"]["per_tick_ms"]["finetune_vlaad_mil"]["token"] > 0.0
    stages = json.loads((out / "stages.json").read_text())
    ft = stages["finetune"]["info"]
    assert {r["epochs"] for r in ft.values()} == {5} and {r["lr"] for r in ft.values()} == {1e-4}
    assert len({r["steps"] for r in ft.values()}) == 1  # same states, same number of steps
    # The real LeRobot classes read what the pipeline wrote.
    base = out / "policies-lerobot"
    assert isinstance(ACTPolicy.from_pretrained(str(base / "pretrained")), ACTPolicy)
    assert adapter.is_risk_injected(adapter.from_pretrained(base / "finetune_vlaad_mil"))
    assert not (base / "finetune_no_token" / adapter.RISK_MARKER_FILE).exists()
    data = out / "policy_data-lerobot"
    a = LeRobotDataset("local", root=data / "finetune_vlaad")
    b = LeRobotDataset("local", root=data / "finetune_vlaad_mil")
    sa, sb = (np.asarray(d.hf_dataset["observation.state"]) for d in (a, b))
    assert sa.shape[1] == len(STATE_NAMES) + 1
    np.testing.assert_array_equal(sa[:, :-1], sb[:, :-1])  # same states, each token's own risk
    assert not np.array_equal(sa[:, -1], sb[:, -1])
    assert "lerobot policy" in (out / "results.md").read_text()
    with pytest.raises(ValueError, match="risk-injected"):
        ACTAgentFactory(str(base / "finetune_vlaad_mil")).build()
