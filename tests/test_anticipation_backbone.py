"""The ``"causal"`` backbone objective: the token's own windows, anticipation labels, balanced."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import BackboneTrainConfig
from vlaad_plugin.training.backbone_training import (
    BACKBONE_OBJECTIVES,
    CausalWindows,
    train_backbone,
)
from vlaad_plugin.training.cache import load_manifest
from vlaad_plugin.training.synthetic import write_synthetic_manifest

LENGTH, SIZE = 16, 32


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("causal")
    man = load_manifest(write_synthetic_manifest(root, 4, 3, length=LENGTH, size=SIZE, seed=1))
    scorer = VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"))
    train = np.array([i for i, r in enumerate(man.records) if r.split == "train"])
    return man, scorer, train


def test_objective_choices_and_validation():
    assert BACKBONE_OBJECTIVES == ("detect", "anticipate", "causal", "oracle")
    assert BackboneTrainConfig().objective == "detect"  # the paper's stays the default
    with pytest.raises(ValueError, match="objective"):
        BackboneTrainConfig(objective="dense")


def test_windows_are_labelled_by_the_horizon_and_exclude_the_aftermath(data):
    man, scorer, train = data
    fps, h = 4.0, 1.0
    cw = CausalWindows(scorer, man, man.records, train, horizon_s=h, skip_bad=False)
    expected_pos, expected_neg = set(), set()
    for e, j in enumerate(cw.caption_row):
        rec = man.records[train[j]]
        for t in range(LENGTH):
            c = rec.collision_frame
            if c is None or c - t > h * fps:
                expected_neg.add((e, t))
            elif c - t > 0:
                expected_pos.add((e, t))
    assert {tuple(p) for p in cw.pos} == expected_pos
    assert {tuple(p) for p in cw.neg} == expected_neg
    # every episode is aligned to its own clip's caption (collision clip where there is one)
    assert all(man.records[train[j]].clip_id for j in cw.caption_row)


def test_draw_is_balanced_and_causal(data):
    man, scorer, train = data
    cw = CausalWindows(scorer, man, man.records, train, horizon_s=1.0, skip_bad=False)
    rng = np.random.default_rng(0)
    x, y, rows = cw.draw(rng, 3)
    k = scorer.config.num_frames
    s = scorer.config.image_size
    assert x.shape == (6, k, s, s, 3) and x.dtype == torch.uint8
    assert y.tolist() == [1.0] * 3 + [0.0] * 3
    assert rows.shape == (6,)
    # a window is the K frames ending at its end frame, the warm-up padded with the first frame
    e, t = cw.pos[0]
    idx = cw.windows[e][t]
    assert idx[-1] == t and idx[0] == max(0, t - k + 1)


def test_causal_objective_trains_the_video_encoder(data):
    man, scorer, train = data
    captions = torch.randn(len(man.records), scorer.config.text_dim)
    before = {n: p.clone() for n, p in scorer.video_encoder.state_dict().items()}
    info = train_backbone(
        scorer,
        man,
        train,
        man.records,
        captions,
        BackboneTrainConfig(steps=2, batch_clips=2, objective="causal", horizon_s=1.0),
        seed=0,
        progress=False,
    )
    assert info["steps"] == 2 and np.isfinite(info["final_loss"]) and info["skipped"] == []
    after = scorer.video_encoder.state_dict()
    assert any(not torch.equal(before[n], after[n]) for n in before)
    assert not any(p.requires_grad for p in scorer.video_encoder.parameters())  # frozen again
