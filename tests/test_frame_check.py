"""The foreign-frame check: recorded training-frame statistics, and RiskToken's warning."""

import json
import warnings

import numpy as np
import pytest
import torch

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
from vlaad_plugin.frames import (
    FRAME_STATS_KEY,
    ForeignFramesWarning,
    FrameCheck,
    FrameStats,
    frame_moments,
)

SIZE = 64
SOURCE = "top-down renders of vlaad_plugin.sim"
SCENES = ("highway", "highway-blocked", "merge", "roundabout", "intersection")


def _sim_frames(scenario: str, seed: int, count: int = 12) -> np.ndarray:
    """`count` frames `(count, S, S, 3)` of the project's own render, driving straight on."""
    from vlaad_plugin.sim.env import make_env, render_frame

    env = make_env(scenario, seed=seed, frame_size=SIZE, observation="none", control_hz=4,
                   frame_hz=4, simulation_hz=8)  # fmt: skip
    env.reset(seed=seed)
    frames = []
    for _ in range(count):
        frames.append(render_frame(env))
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            env.reset(seed=seed + 100)
    env.close()
    return np.stack(frames)


@pytest.fixture(scope="module")
def scorer():
    """A tiny scorer whose checkpoint records sim-render statistics (seeds 0-1, every scene)."""
    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0).eval()
    train = [_sim_frames(s, seed) for s in SCENES for seed in (0, 1)]
    windows = np.stack([clip[i : i + 8] for clip in train for i in range(0, 5)])  # (50, 8, S, S, 3)
    with torch.inference_mode():
        embeds = scorer.embed_clips(windows).double().numpy()  # (30, P)
    scorer.frame_stats = FrameStats.measure(np.concatenate(train), embeds, source=SOURCE)
    return scorer


def _photo_like(seed: int = 0, size: int = SIZE) -> np.ndarray:
    """A smooth natural-image-like frame: sky-to-ground gradients plus fine texture."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / (size - 1)
    base = np.stack([120 + 90 * yy, 150 + 50 * np.sin(3 * xx), 80 + 70 * xx * yy], -1)
    return np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)


def _stream(token, frames, ticks: int = 30) -> list[warnings.WarningMessage]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t in range(ticks):
            token.step(frames[t % len(frames)])
    return [w for w in caught if issubclass(w.category, ForeignFramesWarning)]


@pytest.mark.parametrize("scenario", SCENES)
@pytest.mark.parametrize("seed", [7, 8])
def test_held_out_seeds_of_the_sim_render_pass(scorer, scenario, seed):
    token = RiskToken(scorer, frame_stride=1)
    assert _stream(token, _sim_frames(scenario, seed, count=30)) == []
    assert token.frame_check.checks >= 9  # the first window, then sparsely


def test_stock_highway_env_render_warns_once_naming_the_size(scorer, stock_highway_frames):
    assert stock_highway_frames.shape[1:] == (150, 600, 3)
    caught = _stream(RiskToken(scorer, frame_stride=1), stock_highway_frames, ticks=40)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert message.startswith(f"frames are 150×600, trained on {SIZE}×{SIZE} {SOURCE}")
    assert "aspect 4.00 vs 1.00" in message and "README 'Cameras'" in message


@pytest.mark.parametrize(
    "frame",
    [
        np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),  # noise
        _photo_like(),
    ],
    ids=["uniform-noise", "photo-like"],
)
def test_noise_and_photo_like_frames_warn(scorer, frame):
    caught = _stream(RiskToken(scorer, frame_stride=1), [frame])
    assert len(caught) == 1
    assert "frames look foreign to this scorer" in str(caught[0].message)
    assert "colours differ" in str(caught[0].message)


def test_embedding_outliers_warn_when_pixels_look_fine(scorer):
    stats = scorer.frame_stats.replace(embedding_score_max=1e-3)  # every window is an outlier
    check = FrameCheck(stats, "warn", embed=lambda w: np.ones((len(w), len(stats.embedding_mean))))
    frame = _sim_frames("highway", 7, count=1)
    with pytest.warns(ForeignFramesWarning, match="embeds them far from its training windows"):
        for _ in range(10):
            check.observe(frame, None, lambda n: [0])


def test_warning_once_per_token_and_again_for_a_new_token(scorer):
    noise = np.random.default_rng(1).integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    token = RiskToken(scorer, frame_stride=5)
    assert len(_stream(token, [noise], ticks=200)) == 1
    token.reset()
    assert _stream(token, [noise], ticks=50) == []  # once per token, resets included
    assert len(_stream(RiskToken(scorer, frame_stride=5), [noise], ticks=5)) == 1


def test_sparse_schedule_first_frames_then_every_twentieth(scorer):
    token = RiskToken(scorer, frame_stride=1)
    frames = _sim_frames("highway", 3, count=10)
    _stream(token, frames, ticks=100)
    assert token.frame_check.checks == 8 + 5  # arrivals 0-7, then 8, 28, 48, 68, 88
    token.reset()
    _stream(token, frames, ticks=8)
    assert token.frame_check.checks == 13 + 8


def test_error_flag_raises_and_ignore_silences(scorer):
    noise = np.random.default_rng(2).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    token = RiskToken(scorer, frame_stride=1, on_foreign="error")
    with pytest.raises(ValueError, match="frames look foreign to this scorer"):
        token.step(noise)
    assert _stream(RiskToken(scorer, frame_stride=1, on_foreign="ignore"), [noise]) == []
    with pytest.raises(
        ValueError, match=r"on_foreign must be one of \['warn', 'error', 'ignore'\]"
    ):
        RiskToken(scorer, on_foreign="loud")


def test_asynchronous_token_checks_pixels(scorer):
    noise = np.random.default_rng(3).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    with RiskToken(scorer, frame_stride=1, asynchronous=True) as token:
        assert token.frame_check.embed is None
        assert len(_stream(token, [noise], ticks=10)) == 1


def test_checkpoint_round_trip_and_old_checkpoints(tmp_path, scorer):
    scorer.save_pretrained(tmp_path / "new")
    document = json.loads((tmp_path / "new" / "config.json").read_text())
    assert document[FRAME_STATS_KEY]["version"] == 1
    assert document[FRAME_STATS_KEY]["frame_height"] == SIZE
    assert VLAADScorer.from_pretrained(tmp_path / "new").frame_stats == scorer.frame_stats
    del document[FRAME_STATS_KEY]  # a checkpoint from before frame statistics
    (tmp_path / "new" / "config.json").write_text(json.dumps(document))
    old = VLAADScorer.from_pretrained(tmp_path / "new")
    assert old.frame_stats is None
    noise = np.random.default_rng(4).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    token = RiskToken(old, frame_stride=1)
    assert token.frame_check is None and _stream(token, [noise]) == []


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(extra=1), r"unknown keys \['extra'\]"),
        (lambda d: d[FRAME_STATS_KEY].update(hue=1), r"FrameStats: unknown keys \['hue'\]"),
        (lambda d: d[FRAME_STATS_KEY].update(version=3), r"reads versions \[1, 2\], got 3"),
        (lambda d: d[FRAME_STATS_KEY].update(channel_mean=[1, 2]), "expected 3 channels"),
    ],
)
def test_strict_loading_of_frame_stats(tmp_path, scorer, edit, message):
    scorer.save_pretrained(tmp_path)
    document = json.loads((tmp_path / "config.json").read_text())
    edit(document)
    (tmp_path / "config.json").write_text(json.dumps(document))
    with pytest.raises(ValueError, match=message):
        VLAADScorer.from_pretrained(tmp_path)


def test_moments_match_numpy_on_small_frames():
    frames = np.random.default_rng(5).integers(0, 256, (3, 20, 30, 3), dtype=np.uint8)
    means, stds = frame_moments(frames)
    flat = frames.reshape(3, -1, 3).astype(np.float64)
    np.testing.assert_allclose(means, flat.mean(1), rtol=1e-6)
    np.testing.assert_allclose(stds, flat.std(1), rtol=1e-5)


def test_onnx_token_checks_the_same(tmp_path, scorer):
    pytest.importorskip("onnxruntime")
    path = scorer.export_onnx(tmp_path / "scorer.onnx")
    noise = np.random.default_rng(6).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    token = RiskToken.from_onnx(path, frame_stride=1)
    assert token.frame_check.stats == scorer.frame_stats
    assert token.frame_check.embed is None  # no embedding output in the graph: pixels only
    assert len(_stream(token, [noise])) == 1
    assert _stream(RiskToken.from_onnx(path, frame_stride=1), _sim_frames("merge", 9)) == []
    with pytest.raises(ValueError, match="frames look foreign"):
        RiskToken.from_onnx(path, frame_stride=1, on_foreign="error").step(noise)
