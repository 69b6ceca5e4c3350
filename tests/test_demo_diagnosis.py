"""`vlaad demo` with the diagnosis rows on (smoke preset, every stack): the oracle, placebo and
shield rows are trained / calibrated / evaluated, and the paper's four rows stay golden."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from golden.regenerate import golden_rows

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
        assert got[row] == golden[row], f"{policy} {row} differs from golden"
    diag = results["config"]["diagnosis"]
    stages = json.loads((out / "stages.json").read_text())
    token_steps = stages["finetune"]["info"]["finetune_vlaad_mil"]["steps"]
    for row in ("finetune_oracle", "finetune_placebo"):
        assert diag["finetune"][row]["steps"] == token_steps  # trained exactly as the token rows
        assert diag["finetune"][row]["epochs"] == 5
    cal = diag["shield_calibration"]
    assert all(r.split("@")[0] in results["config"]["train_configs"] for r in cal["routes"])
    for source in ("token", "oracle"):
        assert 0.0 < cal[source]["used"] <= 1.0
    for row in ("baseline_shield", "baseline_oracle_shield"):
        summary = diag["shield"][row]
        assert 0.0 <= summary["intervention_rate"] <= 1.0
        for rec in results["rows"][row]:
            assert rec["shield"]["ticks"] == rec["ticks"]
    placebo = results["rows"]["finetune_placebo"]
    assert all(len(rec["risk"]) == rec["ticks"] for rec in placebo)
    assert (out / "plots" / "rows_ci.png").stat().st_size > 0
    md = (out / "results.md").read_text()
    assert tables.shield_table(results) in md and "pretrained + shield (oracle)" in md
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
