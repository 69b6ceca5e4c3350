"""Tests for vlaad_plugin.training.cache: hit / invalidation / equality with recompute."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data import load_clip
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training.cache import (
    caption_cache,
    clip_window_indices,
    embedding_cache,
    load_manifest,
)
from vlaad_plugin.training.synthetic import write_synthetic_manifest
from vlaad_plugin.windows import make_snippets, snippet_starts

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache_ds")
    return write_synthetic_manifest(root, 3, 3, length=14, size=32, seed=1)


@pytest.fixture(scope="module")
def scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0)


def test_hit_equals_recompute_and_layout(dataset, scorer, tmp_path):
    man = load_manifest(dataset)
    first = embedding_cache(scorer, man, tmp_path, progress=False)
    assert not first.hit and first.backbone_calls > 0
    k, stride = scorer.config.num_frames, scorer.config.snippet_stride
    n_snip = len(snippet_starts(14, k, stride))
    assert first.clip_embeds.shape == (6, scorer.config.video_dim)
    assert first.snippet_offsets.tolist() == [i * n_snip for i in range(7)]
    second = embedding_cache(scorer, man, tmp_path, progress=False)
    assert second.hit and second.backbone_calls == 0
    torch.testing.assert_close(second.snippet_embeds, first.snippet_embeds, rtol=0, atol=0)
    # cache == recompute, for the clip window and the bag of one clip
    rec = man.records[2]
    frames = load_clip(rec, man.root)
    i = second.clip_ids.index(rec.clip_id)
    want_clip = scorer.embed_clips(frames[clip_window_indices(len(frames), k)][None])[0]
    want_bag = scorer.embed_clips(make_snippets(frames, k, stride))
    torch.testing.assert_close(second.clip_embeds[i], want_clip, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(second.bag(i), want_bag, atol=1e-5, rtol=1e-5)
    bags, mask = second.padded_bags()
    assert bags.shape[:2] == mask.shape and bool(mask.all())


def test_invalidates_on_backbone_change(dataset, scorer, tmp_path):
    man = load_manifest(dataset)
    base = embedding_cache(scorer, man, tmp_path, progress=False)
    other = VLAADScorer(ScorerConfig.tiny(), seed=0)
    with torch.no_grad():
        next(other.video_encoder.parameters()).add_(0.01)
    changed = embedding_cache(other, man, tmp_path, progress=False)
    assert not changed.hit and changed.path != base.path
    assert not torch.equal(changed.clip_embeds, base.clip_embeds)
    # heads do not change the key: same backbone, new adapter -> hit
    same = VLAADScorer(ScorerConfig.tiny(), seed=0)
    with torch.no_grad():
        same.detector.weight.add_(1.0)
    assert embedding_cache(same, man, tmp_path, progress=False).hit


def test_invalidates_on_manifest_change(dataset, scorer, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(dataset.parent, root, ignore=shutil.ignore_patterns(".vlaad-cache"))
    path = root / "manifest.jsonl"
    first = embedding_cache(scorer, load_manifest(path), tmp_path / "c", progress=False)
    lines = path.read_text().splitlines()
    row = json.loads(lines[0])
    row["caption"] = "a different caption"
    path.write_text("\n".join([json.dumps(row), *lines[1:]]) + "\n")
    second = embedding_cache(scorer, load_manifest(path), tmp_path / "c", progress=False)
    assert not second.hit and second.path != first.path
    # rewriting a clip's frames (same manifest bytes) also invalidates
    from vlaad_plugin.data import write_frames

    frames = load_clip(load_manifest(path).records[0], root)
    write_frames(frames[::-1].copy(), root / row["frames"], fps=4.0, fsync=False)
    third = embedding_cache(scorer, load_manifest(path), tmp_path / "c", progress=False)
    assert not third.hit and third.path != second.path


def test_bad_clip_error_names_line_and_path(dataset, scorer, tmp_path):
    import shutil

    root = tmp_path / "bad"
    shutil.copytree(dataset.parent, root, ignore=shutil.ignore_patterns(".vlaad-cache"))
    man = load_manifest(root / "manifest.jsonl")
    victim = man.records[3]
    (root / victim.frames).write_bytes(b"not a video")
    with pytest.raises(ValueError, match=r"manifest line 4 .*" + victim.clip_id) as info:
        embedding_cache(scorer, man, tmp_path / "c", progress=False)
    assert victim.frames in str(info.value) and "--skip-bad" in str(info.value)
    got = embedding_cache(scorer, man, tmp_path / "c", progress=False, skip_bad=True)
    assert list(got.skipped) == [victim.clip_id] and victim.clip_id not in got.clip_ids
    assert got.clip_embeds.shape[0] == len(man.records) - 1


def test_short_clip_is_padded(tmp_path, scorer):
    path = write_synthetic_manifest(tmp_path, 1, 1, length=5, size=32, seed=2)
    got = embedding_cache(scorer, load_manifest(path), tmp_path / "c", progress=False)
    assert got.snippet_offsets.tolist() == [0, 1, 2]  # one padded snippet per clip


def test_caption_cache_encodes_unique_once(tmp_path):
    calls = []

    def encode(texts):
        calls.append(list(texts))
        return torch.tensor([[float(len(t)), 1.0] for t in texts])

    caps = ["b c", "a", "b c", "a"]
    out = caption_cache(caps, "fake", encode, tmp_path)
    assert calls == [["a", "b c"]]
    assert out[:, 0].tolist() == [3.0, 1.0, 3.0, 1.0]
    again = caption_cache(caps, "fake", encode, tmp_path)
    assert len(calls) == 1 and torch.equal(again, out)
    caption_cache(caps, "other-encoder", encode, tmp_path)
    assert len(calls) == 2


def test_window_indices():
    assert clip_window_indices(40, 8).tolist() == [0, 6, 11, 17, 22, 28, 33, 39]
    assert clip_window_indices(3, 4).tolist() == [0, 1, 1, 2]
    with pytest.raises(ValueError, match="at least one frame"):
        clip_window_indices(0, 8)
    assert np.all(np.diff(clip_window_indices(100, 8)) > 0)
