"""`train_scorer` / `evaluate_run` with the anticipation rows and the streaming evaluation."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data import load_clip, read_manifest
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.token import RiskToken
from vlaad_plugin.training import BackboneTrainConfig, TrainConfig, evaluate_run, train_scorer
from vlaad_plugin.training.anticipation import AnticipationConfig
from vlaad_plugin.training.streaming_eval import StreamingConfig
from vlaad_plugin.training.synthetic import write_synthetic_manifest
from vlaad_plugin.training.trainer import export_variant


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("antic")
    manifest = write_synthetic_manifest(root, 10, 10, length=16, size=32, seed=0)
    out = train_scorer(
        manifest,
        root / "run",
        epochs=5,
        n_seeds=2,
        variants=("full", "anticipation", "anticipation_mil"),
        scorer_config=ScorerConfig.tiny(text_encoder="minilm"),
        train_config=TrainConfig(batch_size=64),
        backbone_config=BackboneTrainConfig(steps=2, batch_clips=4, objective="anticipate"),
        plots=False,
        progress=False,
        main="anticipation",
        anticipation=AnticipationConfig(horizon_s=1.0),
        streaming=StreamingConfig(horizon_s=1.0),
        balance_agents=True,
    )
    return manifest, out


def test_anticipation_is_the_saved_token_scorer(run):
    manifest, out = run
    scorer = VLAADScorer.from_pretrained(out)
    assert scorer.provenance["variant"] == "anticipation"
    frame = load_clip(read_manifest(manifest)[0], manifest.parent)[0]  # an in-domain frame
    p = RiskToken.from_pretrained(out, frame_stride=5).step(frame)
    assert 0.0 <= p <= 1.0
    heads = sorted(p.name for p in (out / "heads").iterdir())
    assert heads == sorted(
        f"{v}_seed{s}.safetensors"
        for v in ("full", "anticipation", "anticipation_mil")
        for s in (0, 1)
    )
    exported = VLAADScorer.from_pretrained(export_variant(out, "anticipation_mil"))
    assert exported.provenance["variant"] == "anticipation_mil"


def test_metrics_hold_streaming_rows_with_events(run):
    _, out = run
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["anticipation"]["horizon_s"] == 1.0
    assert "n_collision_events" in metrics and "agent_confound" in metrics
    stream = metrics["streaming"]
    assert set(stream["variants"]) == {"full", "anticipation", "anticipation_mil"}
    assert stream["report_split"] == "test" and stream["report_collision_events"] > 0
    for bucket in stream["variants"].values():
        assert len(bucket["per_seed"]) == 2
    table = (out / "table.md").read_text()
    assert "Anticipation (windows, H)" in table and "collision events" in table
    assert "collision events" in (out / "streaming.md").read_text()


def test_evaluate_run_rewrites_the_streaming_metrics(run):
    manifest, out = run
    before = json.loads((out / "metrics.json").read_text())["streaming"]
    metrics = evaluate_run(out, manifest, plots=False, progress=False,
                           streaming=StreamingConfig(horizon_s=1.0))  # fmt: skip
    assert metrics["streaming"]["variants"].keys() == before["variants"].keys()
    a = metrics["streaming"]["variants"]["full"]["per_seed"][0]["overall"]
    b = before["variants"]["full"]["per_seed"][0]["overall"]
    assert a["window_auc"] == pytest.approx(b["window_auc"], nan_ok=True)


def test_unknown_main_variant_is_refused(tmp_path):
    manifest = write_synthetic_manifest(tmp_path, 3, 3, length=10, size=32)
    with pytest.raises(ValueError, match="main"):
        train_scorer(manifest, tmp_path / "r", main="zero_shot", progress=False, plots=False)


def test_streaming_draws_no_global_random_numbers(tmp_path):
    """The pipeline's scorers stage runs the streaming evaluation: it must leave every global
    generator as it found it, so the stages after it (and the smoke goldens) do not move."""
    manifest = write_synthetic_manifest(tmp_path, 5, 5, length=12, size=32, seed=1)
    kwargs = dict(epochs=1, n_seeds=1, variants=("full",), plots=False, progress=False,
                  scorer_config=ScorerConfig.tiny(text_encoder="minilm"),
                  backbone_config=BackboneTrainConfig(steps=1, batch_clips=2))  # fmt: skip
    states = []
    for i, streaming in enumerate((None, StreamingConfig())):
        torch.manual_seed(0), np.random.seed(0), random.seed(0)
        train_scorer(manifest, tmp_path / f"r{i}", streaming=streaming, **kwargs)
        states.append((torch.get_rng_state(), np.random.get_state()[1].copy(), random.random()))
    assert torch.equal(states[0][0], states[1][0])
    assert np.array_equal(states[0][1], states[1][1]) and states[0][2] == states[1][2]
