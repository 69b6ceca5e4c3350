import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file
from transformers import XCLIPConfig, XCLIPModel

from vlaad_plugin import ScorerConfig, VLAADScorer
from vlaad_plugin.backbone import VideoEncoder
from vlaad_plugin.scorer import lse_pool


@pytest.fixture(scope="module")
def scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0)


def clips(rng, batch=2, k=8, size=32):
    return rng.integers(0, 256, (batch, k, size, size, 3), dtype=np.uint8)


def test_same_seed_same_weights_and_no_global_rng_side_effect():
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    a = VLAADScorer(ScorerConfig.tiny(), seed=7)
    assert torch.equal(torch.rand(1), expected_next)  # construction did not consume global RNG
    b = VLAADScorer(ScorerConfig.tiny(), seed=7)
    c = VLAADScorer(ScorerConfig.tiny(), seed=8)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert all(torch.isfinite(v).all() for v in sa.values())


def test_backbone_is_frozen_and_stays_in_eval(scorer):
    assert not any(p.requires_grad for p in scorer.video_encoder.parameters())
    assert all(p.requires_grad for p in scorer.adapter.parameters())
    scorer.train()
    assert not scorer.video_encoder.training and scorer.adapter.training
    scorer.eval()


def test_video_path_equals_xclip_get_video_features():
    config = XCLIPConfig(**ScorerConfig.tiny().xclip)
    torch.manual_seed(0)
    model = XCLIPModel(config).eval()
    encoder = VideoEncoder.from_xclip(model).eval()
    pixels = torch.randn(2, 8, 3, 64, 64)
    with torch.no_grad():
        ours = encoder(pixels)
        theirs = model.get_video_features(pixel_values=pixels).pooler_output
    torch.testing.assert_close(ours, theirs, rtol=0, atol=0)


def test_preprocessing_matches_a_hand_computation(scorer):
    rng = np.random.default_rng(0)
    frames = rng.integers(
        0, 256, (2, 64, 64, 3), dtype=np.uint8
    )  # already at image_size: no resize
    pixels = scorer.pixel_values(torch.from_numpy(frames))
    mean = np.array(scorer.config.image_mean).reshape(1, 3, 1, 1)
    std = np.array(scorer.config.image_std).reshape(1, 3, 1, 1)
    expected = (frames.transpose(0, 3, 1, 2) / 255.0 - mean) / std
    np.testing.assert_allclose(pixels.numpy(), expected, atol=1e-5)
    wide = rng.integers(0, 256, (1, 48, 96, 3), dtype=np.uint8)
    assert scorer.pixel_values(torch.from_numpy(wide)).shape == (1, 3, 64, 64)


def test_clip_and_bag_scores_agree(scorer):
    rng = np.random.default_rng(1)
    bag = rng.integers(0, 256, (2, 3, 8, 32, 32, 3), dtype=np.uint8)
    snippet_logits, bag_logit = scorer.score_bags(bag)
    assert snippet_logits.shape == (2, 3) and bag_logit.shape == (2,)
    direct = scorer.score_clips(bag.reshape(6, 8, 32, 32, 3)).view(2, 3)
    torch.testing.assert_close(snippet_logits, direct, rtol=0, atol=1e-6)
    torch.testing.assert_close(bag_logit, lse_pool(direct, scorer.config.mil_gamma))
    probs = scorer.predict_proba(bag[0])
    assert probs.dtype == np.float32 and ((probs > 0) & (probs < 1)).all()


@settings(max_examples=30, deadline=None)
@given(z=st.lists(st.floats(-20, 20), min_size=1, max_size=12))
def test_lse_pool_lies_between_mean_and_max(z):
    z = torch.tensor(z, dtype=torch.float64)
    pooled = lse_pool(z, 10.0)
    assert z.mean() - 1e-9 <= pooled <= z.max() + 1e-9
    torch.testing.assert_close(lse_pool(z, 1e-8), z.mean(), rtol=0, atol=1e-5)
    torch.testing.assert_close(lse_pool(z, 1e4), z.max(), rtol=0, atol=1e-3)


def test_gradients_reach_heads_not_backbone(scorer):
    rng = np.random.default_rng(2)
    scorer.zero_grad()
    scorer(clips(rng)).sum().backward()
    assert scorer.detector.weight.grad is not None and scorer.adapter[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in scorer.video_encoder.parameters())


def test_trainable_backbone_gets_gradients():
    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0, train_backbone=True)
    scorer(clips(np.random.default_rng(3))).sum().backward()
    assert scorer.video_encoder.visual_projection.weight.grad.abs().sum() > 0


def test_without_adapter_the_detector_reads_the_embedding():
    scorer = VLAADScorer(ScorerConfig.tiny(use_adapter=False), seed=0)
    assert isinstance(scorer.adapter, torch.nn.Identity)
    assert scorer.detector.in_features == scorer.config.video_dim


def test_save_load_round_trip_is_bitwise(tmp_path, scorer):
    scorer.threshold = 0.37
    scorer.provenance = {"seed": 0, "data": "synthetic"}
    scorer.save_pretrained(tmp_path)
    loaded = VLAADScorer.from_pretrained(tmp_path)
    batch = clips(np.random.default_rng(4))
    assert torch.equal(loaded.score_clips(batch), scorer.score_clips(batch))
    assert loaded.threshold == 0.37 and loaded.provenance == {"seed": 0, "data": "synthetic"}
    assert not any(p.suffix == ".tmp" for p in tmp_path.iterdir())
    scorer.threshold = 0.5


@pytest.fixture
def saved(tmp_path, scorer):
    scorer.save_pretrained(tmp_path)
    return tmp_path


def test_missing_extra_and_mismatched_tensors_are_named(saved):
    path = saved / "model.safetensors"
    state = load_file(path)
    key = "detector.weight"
    state.pop(key)
    state["risk_extra"] = torch.zeros(1)
    state["detector.bias"] = torch.zeros(2)
    save_file(state, path)
    with pytest.raises(ValueError) as err:
        VLAADScorer.from_pretrained(saved)
    text = str(err.value)
    assert "missing ['detector.weight']" in text and "unexpected ['risk_extra']" in text
    assert "detector.bias: expected (1,) torch.float32, got (2,) torch.float32" in text


def test_corrupt_weights_are_a_value_error(saved):
    (saved / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="is not a readable safetensors file"):
        VLAADScorer.from_pretrained(saved)


def test_nan_weights_are_rejected(saved):
    path = saved / "model.safetensors"
    state = load_file(path)
    state["detector.weight"] = torch.full_like(state["detector.weight"], float("nan"))
    save_file(state, path)
    with pytest.raises(ValueError, match=r"non-finite values in \['detector.weight'\]"):
        VLAADScorer.from_pretrained(saved)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format_version=99), "unknown format_version 99"),
        (
            lambda d: d.update(format="something-else"),
            "expected format 'vlaad-scorer', got 'something-else'",
        ),
        (lambda d: d["config"].update(adaptor=1), r"ScorerConfig: unknown keys \['adaptor'\]"),
        (
            lambda d: d.update(threshold=1.5),
            r"threshold must be a probability in \[0, 1\], got 1.5",
        ),
    ],
)
def test_bad_config_json(saved, edit, message):
    doc = json.loads((saved / "config.json").read_text())
    edit(doc)
    (saved / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message):
        VLAADScorer.from_pretrained(saved)


def test_not_a_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="config.json is missing"):
        VLAADScorer.from_pretrained(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not valid JSON"):
        VLAADScorer.from_pretrained(tmp_path)


@pytest.mark.parametrize(
    ("value", "error", "message"),
    [
        (
            np.zeros((2, 8, 32, 32, 3), np.float32),
            TypeError,
            r"got float32 in \[0, 1\] — already normalised\?",
        ),
        (np.full((2, 8, 32, 32, 3), np.nan, np.float32), TypeError, "contains NaN/inf"),
        (np.zeros((8, 32, 32, 3), np.uint8), ValueError, r"got shape \(8, 32, 32, 3\) \(4 dims\)"),
        (
            np.zeros((2, 8, 3, 32, 32), np.uint8),
            ValueError,
            "channels-first\\? expected channels last",
        ),
        (np.zeros((2, 4, 32, 32, 3), np.uint8), ValueError, "exactly 8 frames per clip .* got 4"),
        ([[1, 2, 3]], TypeError, "got list"),
    ],
)
def test_bad_clips(scorer, value, error, message):
    with pytest.raises(error, match=message):
        scorer.score_clips(value)
