"""Tests for vlaad_plugin.training.curves (a tiny backbone on a synthetic manifest)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data.manifest import ClipRecord
from vlaad_plugin.training import curves as C
from vlaad_plugin.training.backbone_training import BACKBONE_OBJECTIVES, BackboneTrainConfig
from vlaad_plugin.training.heads import TrainConfig
from vlaad_plugin.training.synthetic import write_synthetic_manifest


def test_subsample_is_stratified_and_seeded():
    recs = [
        ClipRecord(f"c{i}", f"c{i}.avi", "collision" if i < 4 else "normal", "x", "train")
        for i in range(12)
    ]
    idx = np.arange(12)
    half = C.subsample(recs, idx, 0.5, seed=0)
    assert sum(recs[i].label == "collision" for i in half) == 2 and half.size == 6
    assert np.array_equal(half, C.subsample(recs, idx, 0.5, seed=0))
    assert np.array_equal(C.subsample(recs, idx, 1.0, seed=0), idx)


def test_curve_points_and_files(tmp_path):
    manifest = write_synthetic_manifest(tmp_path, 8, 8, length=12, size=32, seed=0)
    doc = C.backbone_curve(
        manifest,
        tmp_path / "curve",
        steps=(0, 2),
        fractions=(0.5,),
        scorer_config=ScorerConfig.tiny(text_encoder="minilm"),
        backbone_config=BackboneTrainConfig(batch_clips=2),
        train_config=TrainConfig(epochs=2),
    )
    assert [p["steps"] for p in doc["steps"]] == [0, 2]
    assert all(0.0 <= p["val_auc"] <= 1.0 for p in doc["steps"] + doc["fractions"])
    _check_streaming(doc, doc["steps"] + doc["fractions"])
    assert doc["objective"] == "detect"
    assert doc["fractions"][0]["steps"] == 2
    saved = json.loads((tmp_path / "curve" / "curve.json").read_text())
    assert saved["steps"] == doc["steps"]
    assert (tmp_path / "curve" / "curve.png").stat().st_size > 1000


def _check_streaming(doc, points):
    """Every point has the streaming figures: in [0, 1], NaN only without collision events."""
    stream = doc["streaming"]
    assert stream["config"]["threshold_split"] == stream["config"]["report_split"] == "val"
    assert stream["episodes"] >= 2 and stream["horizon_s"] > 0
    for p in points:
        for key in ("val_window_auc", "val_window_ap"):
            v = p[key]
            ok = math.isfinite(v) and 0.0 <= v <= 1.0
            assert ok or stream["collision_events"] == 0, (key, v)


def _with_oracle_risk(manifest):
    """The manifest with a made-up recorded oracle risk (rising over the 4 pre-impact frames)."""
    lines = [json.loads(line) for line in manifest.read_text().splitlines()]
    for rec in lines:
        risk = np.zeros(rec["num_frames"])
        c = rec.get("collision_frame")
        if c is not None:
            risk[max(0, c - 4) : c] = np.linspace(0.2, 0.8, c - max(0, c - 4))
            risk[c:] = 1.0
        rec["meta"] = {**(rec.get("meta") or {}), "oracle_risk": risk.round(4).tolist()}
    out = manifest.with_name("with_oracle.jsonl")
    out.write_text("".join(json.dumps(r) + "\n" for r in lines))
    return out


@pytest.mark.parametrize("objective", ["anticipate", "oracle"])
def test_cli_objective_and_streaming_figures(tmp_path, objective):
    manifest = write_synthetic_manifest(tmp_path, 6, 6, length=12, size=32, seed=1)
    if objective == "oracle":
        manifest = _with_oracle_risk(manifest)
    out = tmp_path / "curve"
    argv = ["--manifest", str(manifest), "--out", str(out), "--preset", "tiny", "--steps", "0,1",
            "--epochs", "2", "--objective", objective, "--backbone-batch", "2"]  # fmt: skip
    assert C.main(argv) == 0
    saved = json.loads((out / "curve.json").read_text())
    assert saved["objective"] == objective
    assert saved["backbone_config"]["objective"] == objective
    assert saved["backbone_config"]["batch_clips"] == 2
    assert saved["streaming"]["collision_events"] >= 1  # synthetic val: one collision clip
    _check_streaming(saved, saved["steps"])
    assert all(math.isfinite(p["val_window_auc"]) for p in saved["steps"])
    oracle = saved["streaming"]["oracle"]  # the reference row: only with a recorded risk
    if objective == "oracle":
        assert set(oracle) == {"val_window_auc", "val_window_ap"}
        assert oracle["val_window_auc"] > 0.9  # the made-up risk ranks the windows almost exactly
    else:
        assert oracle is None
    assert (out / "curve.png").stat().st_size > 1000


def test_cli_refuses_unknown_objective(tmp_path, capsys):
    assert "bogus" not in BACKBONE_OBJECTIVES
    with pytest.raises(SystemExit) as err:
        C.main(["--manifest", str(tmp_path / "m.jsonl"), "--out", str(tmp_path), "--objective",
                "bogus"])  # fmt: skip
    assert err.value.code == 2
    assert "invalid choice: 'bogus'" in capsys.readouterr().err


def test_curve_needs_validation_episodes(tmp_path):
    manifest = write_synthetic_manifest(tmp_path, 4, 4, length=12, size=32, splits=("train",))
    with pytest.raises(ValueError, match="clips with split 'val'"):
        C.backbone_curve(manifest, tmp_path / "curve", steps=(0,),
                         scorer_config=ScorerConfig.tiny(text_encoder="minilm"))  # fmt: skip
