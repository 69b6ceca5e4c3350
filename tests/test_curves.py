"""Tests for vlaad_plugin.training.curves (a tiny backbone on a synthetic manifest)."""

from __future__ import annotations

import json

import numpy as np

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data.manifest import ClipRecord
from vlaad_plugin.training import curves as C
from vlaad_plugin.training.backbone_training import BackboneTrainConfig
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
    assert doc["fractions"][0]["steps"] == 2
    saved = json.loads((tmp_path / "curve" / "curve.json").read_text())
    assert saved["steps"] == doc["steps"]
    assert (tmp_path / "curve" / "curve.png").stat().st_size > 1000
