"""Tests for vlaad_plugin.training.episodes: stitching clips into episodes, causal scoring that
matches RiskToken tick for tick, the on-disk cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data.manifest import ClipRecord
from vlaad_plugin.rates import Rates
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.token import RiskToken
from vlaad_plugin.training import episodes as E
from vlaad_plugin.training import streaming as S
from vlaad_plugin.training.cache import LoadedManifest

L = 20  # clip frames


def _rec(clip_id, start, label="normal", cf=None, parent=None, split="train", meta=True):
    return ClipRecord(
        clip_id=clip_id,
        frames=f"clips/{clip_id}.avi",
        label=label,
        caption="a car",
        split=split,
        collision_frame=cf,
        num_frames=L,
        fps=4.0,
        agent="degraded" if label == "collision" else "expert",
        scenario="highway/v0",
        parent_id=parent,
        infraction=(
            {"type": "vehicle", "frame": 0, "message": "m", "scenario": "s"}
            if label == "collision"
            else None
        ),
        meta={"episode_start_frame": start} if meta else {},
    )


def _records():
    col = "train-highway-v0-s1"
    nor = "train-highway-v0-s2"
    return [
        _rec(f"{col}-c0", 10, "collision", 8, f"{col}-c0"),  # collision at episode frame 18
        _rec(f"{col}-c0a1", 5, "collision", 13, f"{col}-c0"),
        _rec(f"{nor}-n0", 0, parent=f"{nor}-n"),
        _rec(f"{nor}-n1", 20, parent=f"{nor}-n"),  # touches n0: one stretch 0..40
        _rec(f"{nor}-n2", 60, parent=f"{nor}-n"),  # a gap: its own stretch
        _rec("loose", 0, meta=False),  # no episode metadata: an episode of its own
    ]


def test_stitching_merges_overlapping_and_touching_clips():
    eps = E.stitch_episodes(_records())
    by_id = {e.episode_id: e for e in eps}
    assert set(by_id) == {
        "train-highway-v0-s1@5",
        "train-highway-v0-s2@0",
        "train-highway-v0-s2@60",
        "loose@0",
    }
    col = by_id["train-highway-v0-s1@5"]
    assert (col.start, col.length, col.collision_frame) == (5, 25, 13)
    assert [off for _, off in col.parts] == [0, 5]
    assert col.scenario == "highway" and col.agent == "degraded"
    assert by_id["train-highway-v0-s2@0"].length == 40
    assert by_id["train-highway-v0-s2@60"].collision_frame is None


def test_a_mixed_camera_collection_gives_one_episode_per_camera_with_its_render():
    sim = _rec("train-merge-v0-s3-c0", 0, "collision", 12, "train-merge-v0-s3-c0")
    stock = _rec("train-merge-v0-s3-stock-c0", 0, "collision", 12, "train-merge-v0-s3-stock-c0")
    sim.meta["camera"] = {"family": "sim", "frame_size": 128}
    stock.meta["camera"] = {"family": "stock", "env_id": "merge-v0", "screen_height": 150,
                            "screen_width": 600, "scaling": 5.5}  # fmt: skip
    eps = {e.episode_id: e for e in E.stitch_episodes([sim, stock])}
    assert eps["train-merge-v0-s3@0"].camera == "sim"
    assert eps["train-merge-v0-s3-stock@0"].camera == "stock 150x600"
    assert {e.camera for e in E.stitch_episodes(_records())} == {"sim"}  # no camera recorded
    trace = E.episode_trace(eps["train-merge-v0-s3-stock@0"], np.zeros(L))
    assert trace.meta == {"split": "train", "camera": "stock 150x600"}
    assert (trace.collision_tick, trace.scenario, trace.source) == (12, "highway", "degraded")


def test_stitching_refuses_clips_that_disagree_on_the_collision():
    recs = _records()[:2]
    recs[1] = _rec(recs[1].clip_id, 5, "collision", 12, recs[1].parent_id)
    with pytest.raises(ValueError, match="disagree"):
        E.stitch_episodes(recs)


def _index_loader(rec, root):
    """Frames whose pixels hold their episode frame index (so stitching is checkable)."""
    start = rec.meta.get("episode_start_frame", 0)
    idx = np.arange(start, start + L, dtype=np.uint8)
    return np.broadcast_to(idx[:, None, None, None], (L, 4, 4, 3)).copy()


def test_loaded_frames_are_the_episode_in_order():
    eps = E.stitch_episodes(_records())
    col = next(e for e in eps if e.episode_id.endswith("s1@5"))
    frames = E.load_episode_frames(col, "/nowhere", _index_loader)
    assert frames.shape == (25, 4, 4, 3)
    assert frames[:, 0, 0, 0].tolist() == list(range(5, 30))


def test_causal_window_index_is_the_warm_up_rule():
    idx = E.causal_window_index(5, 3)
    assert idx.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]


@pytest.fixture(scope="module")
def scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0).eval()


def _random_episode(tmp_path: Path, n: int = 13):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(n, 64, 64, 3), dtype=np.uint8)
    rec = ClipRecord(
        "ep",
        "clips/ep.avi",
        "collision",
        "c",
        "val",
        collision_frame=min(9, n - 1),
        num_frames=n,
        fps=4.0,
    )
    man = LoadedManifest(tmp_path / "manifest.jsonl", [rec], {"ep": 1})
    return frames, man, E.stitch_episodes([rec])


def test_episode_trace_equals_risk_token_frame_by_frame(scorer, tmp_path):
    frames, man, eps = _random_episode(tmp_path)
    emb = E.embed_episodes(scorer, man, eps, None, loader=lambda r, root: frames, batch_size=4)
    (trace,) = E.episode_traces(scorer, emb)
    token = RiskToken(scorer, frame_stride=1)
    expected = np.array([token.step(f) for f in frames])
    assert trace.collision_tick == 9 and trace.hz == 4.0
    np.testing.assert_allclose(trace.risk, expected, atol=1e-5)


def test_tick_trace_equals_risk_token_at_stride_5(scorer, tmp_path):
    frames, man, eps = _random_episode(tmp_path, n=6)
    emb = E.embed_episodes(scorer, man, eps, None, loader=lambda r, root: frames)
    (trace,) = E.episode_traces(scorer, emb)
    rates = Rates(control_hz=20.0, frame_hz=4.0)
    ticks = S.to_ticks(trace, rates)
    token = RiskToken(scorer, frame_stride=rates.frame_stride)
    got = [token.step(frames[t // 5] if t % 5 == 0 else None) for t in range(5 * len(frames))]
    np.testing.assert_allclose(ticks.risk, np.array(got), atol=1e-5)
    assert ticks.collision_tick == 25  # frame 5 arrives at tick 25


def test_cache_hit_returns_the_same_embeddings(scorer, tmp_path):
    frames, man, eps = _random_episode(tmp_path)
    man.path.write_text("{}\n")  # the cache key hashes the manifest file
    calls = []

    def loader(rec, root):
        calls.append(rec.clip_id)
        return frames

    a = E.embed_episodes(scorer, man, eps, tmp_path / "cache", loader=loader)
    b = E.embed_episodes(scorer, man, eps, tmp_path / "cache", loader=loader)
    assert not a.hit and b.hit and calls == ["ep"]
    assert torch.equal(a.embeds, b.embeds) and torch.equal(a.offsets, b.offsets)


def test_episode_windows_for_training(scorer, tmp_path):
    frames, man, eps = _random_episode(tmp_path)
    emb = E.embed_episodes(scorer, man, eps, None, loader=lambda r, root: frames)
    w = E.episode_windows(emb, [0], 8, None, torch.tensor([0]), stride=2)
    assert w.end_frame.tolist() == [7, 9, 11]  # full windows only
    assert torch.equal(w.embeds, emb.of(0)[[7, 9, 11]])
    labels, valid = w.labels(2.0)
    assert labels.tolist() == [1, 0, 0] and valid.tolist() == [True, False, False]
