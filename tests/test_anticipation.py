"""Tests for vlaad_plugin.training.anticipation: window labels, the horizon, bags, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import anticipation as A
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.cache import embedding_cache, load_manifest
from vlaad_plugin.training.heads import TrainConfig, align_data, make_head, split_indices
from vlaad_plugin.training.synthetic import write_synthetic_manifest
from vlaad_plugin.windows import snippet_starts


def test_window_labels_hand_made():
    ends = np.array([10, 11, 12, 15, 19, 20, 25])  # lead to c = 20: 10 9 8 5 1 0 -5
    labels, valid = A.window_labels(ends, 20, fps=4.0, horizon_s=2.0)
    assert labels.tolist() == [0, 0, 1, 1, 1, 0, 0]
    assert valid.tolist() == [True] * 5 + [False, False]
    labels, valid = A.window_labels(ends, 20, 4.0, 2.0, after_impact="positive")
    assert labels.tolist() == [0, 0, 1, 1, 1, 1, 1] and valid.all()
    labels, valid = A.window_labels(ends, None, 4.0, 2.0)
    assert not labels.any() and valid.all()
    with pytest.raises(ValueError, match="after_impact"):
        A.window_labels(ends, 20, 4.0, 2.0, after_impact="drop")


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 80), st.floats(0.25, 5.0), st.sampled_from([4.0, 20.0]))
def test_positives_are_exactly_the_horizon_before_impact(c, horizon, fps):
    ends = np.arange(100)
    labels, valid = A.window_labels(ends, c, fps, horizon)
    lead_s = (c - ends) / fps
    assert np.array_equal(valid, ends < c)
    assert np.array_equal(labels.astype(bool), (lead_s > 0) & (lead_s <= horizon + 1e-9))


def test_default_horizon_from_the_data():
    assert A.default_horizon_s([10, 20, 30], fps=4.0) == 2.0  # history 5 s: H = 2 s
    assert A.default_horizon_s([4, 6, 8], fps=4.0) == 0.75  # history 1.5 s: H = 3 frames
    assert A.default_horizon_s([1], fps=4.0) == 0.25  # at least one frame
    assert A.default_horizon_s([], fps=4.0) == 2.0


def test_config_is_strict():
    assert A.AnticipationConfig().horizon_s is None
    assert A.AnticipationConfig(horizon_s=2).horizon_s == 2.0
    with pytest.raises(ValueError, match="unknown keys"):
        A.AnticipationConfig.from_dict({"horizon": 2.0})
    with pytest.raises(ValueError, match="after_impact"):
        A.AnticipationConfig(after_impact="drop")
    with pytest.raises(ValueError, match="horizon_s"):
        A.AnticipationConfig(horizon_s=0.0)


def _windows(p: int = 8, captions: bool = True) -> A.WindowSet:
    """Stream 0: collision at frame 20, windows ending 7 11 15 19 23 (K 8, stride 4); stream 1:
    normal, windows ending 7 11 15."""
    ends = np.array([7, 11, 15, 19, 23, 7, 11, 15])
    return A.WindowSet(
        embeds=torch.arange(8 * p, dtype=torch.float32).view(8, p),
        stream=np.array([0] * 5 + [1] * 3),
        end_frame=ends,
        collision_frame=[20, None],
        fps=[4.0, 4.0],
        captions=torch.randn(2, 4) if captions else None,
        caption_ids=torch.tensor([0, 1]),
    )


def test_bags_single_windows_and_mil():
    w = _windows()
    labels, valid = w.labels(2.0)
    assert labels.tolist() == [0, 0, 1, 1, 0, 0, 0, 0]  # leads 13 9 5 1 (-3: invalid)
    assert valid.tolist() == [True] * 4 + [False] + [True] * 3
    single = A.anticipation_bags(w, 2.0, mil=False)
    assert single.bags.shape == (7, 1, 8)
    assert single.labels.tolist() == [0, 0, 0, 0, 0, 1, 1]
    # the two early windows of the collision stream are negatives without a caption
    assert single.aligned.tolist() == [False, False, True, True, True, True, True]
    mil = A.anticipation_bags(w, 2.0, mil=True)
    assert mil.bags.shape == (6, 2, 8)
    assert mil.labels.tolist() == [0, 0, 0, 0, 0, 1]
    assert mil.mask.sum(1).tolist() == [1, 1, 1, 1, 1, 2]
    assert torch.equal(mil.bags[5], w.embeds[[2, 3]])


def _separable(n_streams: int, seed: int, p: int):
    """Collision streams whose windows within 2 s of the impact carry a +3 shift on feature 0."""
    rng = np.random.default_rng(seed)
    embeds, stream, ends, collision = [], [], [], []
    for s in range(n_streams):
        e = np.arange(7, 40)
        c = int(rng.integers(20, 36)) if s % 2 == 0 else None
        x = rng.normal(size=(e.size, p)).astype(np.float32)
        if c is not None:
            x[(c - e > 0) & (c - e <= 8), 0] += 3.0
        embeds.append(x)
        stream += [s] * e.size
        ends.append(e)
        collision.append(c)
    ids = torch.tensor([0 if c is not None else 1 for c in collision])
    caps = torch.randn(2, 384)[ids]
    return A.WindowSet(
        torch.from_numpy(np.concatenate(embeds)),
        np.array(stream),
        np.concatenate(ends),
        collision,
        [4.0] * n_streams,
        caps,
        ids,
    )


@pytest.mark.parametrize("variant", list(A.ANTICIPATION_VARIANTS))
def test_training_learns_a_separable_anticipation_signal(variant):
    scorer = VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"), seed=0)
    p = scorer.config.video_dim
    train, val = _separable(12, 0, p), _separable(8, 1, p)
    cfg = TrainConfig(epochs=30, batch_size=64)
    res = A.train_anticipation(scorer, train, val, variant, 0, cfg, A.AnticipationConfig(), 2.0)
    assert res.variant == variant and res.mil and 0.0 < res.threshold < 1.0
    assert len(res.losses) == 30 and res.loss_weights  # text on: uncertainty weights
    head = make_head(scorer, res.use_adapter, 0)
    head.load_state_dict({**head.state_dict(), **res.state})
    labels, valid = val.labels(2.0)
    auc = M.roc_auc(labels[valid], A.window_logits(head, val.embeds)[valid])
    # MIL asks only one window of each horizon to fire, so fewer positive windows rank high
    assert auc > (0.9 if variant == "anticipation" else 0.75)
    again = A.train_anticipation(scorer, train, val, variant, 0, cfg, A.AnticipationConfig(), 2.0)
    assert all(torch.equal(res.state[k], again.state[k]) for k in res.state)  # seeded


def test_training_without_text_and_unknown_variant():
    scorer = VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"), seed=0)
    w = _separable(6, 2, scorer.config.video_dim)
    res = A.train_anticipation(
        scorer,
        w,
        w,
        "anticipation",
        1,
        TrainConfig(epochs=2),
        A.AnticipationConfig(text=False),
        2.0,
    )
    assert res.loss_weights == {}
    with pytest.raises(ValueError, match="variant"):
        A.train_anticipation(
            scorer, w, w, "full", 0, TrainConfig(epochs=1), A.AnticipationConfig(), 2.0
        )


def test_windows_from_the_clip_cache_and_all_variants(tmp_path):
    man = load_manifest(write_synthetic_manifest(tmp_path, 5, 5, length=16, size=32, seed=2))
    scorer = VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"), seed=0)
    cache = embedding_cache(scorer, man, tmp_path / "cache", progress=False)
    data = align_data(man, cache, torch.randn(len(man.records), 384))
    splits = split_indices(data.records, 0, 0.2)
    k, stride = scorer.config.num_frames, scorer.config.snippet_stride
    w = A.windows_from_cache(data, splits["train"], k, stride)
    starts = snippet_starts(16, k, stride)
    assert w.embeds.shape[0] == starts.size * splits["train"].size
    assert w.end_frame[: starts.size].tolist() == (starts + k - 1).tolist()
    assert torch.equal(w.embeds[: starts.size], cache.bag(int(splits["train"][0])))
    res = A.train_anticipation_variants(
        scorer, data, splits, list(A.ANTICIPATION_VARIANTS), [0, 1], TrainConfig(epochs=2),
        A.AnticipationConfig(), 1.0,
    )  # fmt: skip
    assert [(r.variant, r.seed) for r in res] == [
        ("anticipation", 0), ("anticipation", 1), ("anticipation_mil", 0), ("anticipation_mil", 1)
    ]  # fmt: skip
