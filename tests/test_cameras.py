"""Cameras: stock highway-env renders in collection, the letterbox rule, multi-family frame stats."""

from __future__ import annotations

import hashlib
import json
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from test_collect import TINY

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
from vlaad_plugin.collect import CollectConfig, collect_shard, make_shards
from vlaad_plugin.data import load_clip, read_manifest
from vlaad_plugin.frames import ForeignFramesWarning, FrameStats, colour_scores
from vlaad_plugin.preprocess import FramePreprocessor, fold, fold_rows, letterbox
from vlaad_plugin.sim import (
    STOCK_ENV_IDS,
    StockCamera,
    make_env,
    render_camera,
    render_frame,
    stock_camera,
)
from vlaad_plugin.training.cache import backbone_hash
from vlaad_plugin.training.trainer import build_scorer

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

# sha256 of the first two TINY shards' records and clip files, made by the code before the camera
# option existed (git archive of dd5bec6): the default collection must stay byte-identical.
TINY_DEFAULT_SHA256 = "d5b8a986a3742d7fd77c5393d1a1e529cb8fa1b4e75dc1e26b51e1ed0e9317ac"
STOCK_DEFAULTS = {  # highway-env 1.12.1's default_config of each stock env
    "highway-fast-v0": (600, 150, 5.5, (0.3, 0.5)),
    "merge-v0": (600, 150, 5.5, (0.3, 0.5)),
    "roundabout-v0": (600, 600, 5.5, (0.5, 0.6)),
    "intersection-v0": (600, 600, 7.15, (0.5, 0.6)),
}


def _tiny_hash(config: CollectConfig, out) -> str:
    h = hashlib.sha256()
    for shard in make_shards(config)[:2]:
        for r in collect_shard(config, shard, out):
            h.update(json.dumps(r.to_json(), sort_keys=True).encode())
            h.update((out / r.frames).read_bytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- cameras
@pytest.mark.parametrize("scenario", sorted(STOCK_ENV_IDS))
def test_stock_camera_is_the_matching_envs_default(scenario):
    cam = stock_camera(scenario)
    width, height, scaling, centre = STOCK_DEFAULTS[STOCK_ENV_IDS[scenario]]
    assert (cam.screen_width, cam.screen_height) == (width, height)
    assert cam.scaling == pytest.approx(scaling) and cam.centering_position == centre
    assert StockCamera.from_dict(cam.to_dict()) == cam


def test_stock_camera_range_is_drawn_from_the_generator():
    draws = [
        stock_camera(
            "merge",
            scaling_range=(0.8, 1.25),
            centering_jitter=0.05,
            rng=np.random.default_rng(seed),
        )  # fmt: skip
        for seed in range(20)
    ]
    assert all(5.5 * 0.8 - 1e-3 <= c.scaling <= 5.5 * 1.25 + 1e-3 for c in draws)
    assert all(abs(c.centering_position[0] - 0.3) <= 0.05 + 1e-9 for c in draws)
    assert len({c.scaling for c in draws}) == 20
    again = stock_camera("merge", scaling_range=(0.8, 1.25), centering_jitter=0.05,
                         rng=np.random.default_rng(3))  # fmt: skip
    assert again == draws[3]
    with pytest.raises(ValueError, match="no stock env for scenario 'parking'"):
        stock_camera("parking")
    with pytest.raises(ValueError, match="centering_position"):
        StockCamera("merge-v0", 600, 150, 5.5, (1.5, 0.5))


@pytest.mark.parametrize("scenario", ["highway", "intersection"])
def test_render_camera_films_the_stock_view_and_leaves_the_sim_render_alone(scenario):
    env = make_env(scenario, seed=3, frame_size=64, observation="none", control_hz=4,
                   frame_hz=4, simulation_hz=8)  # fmt: skip
    env.reset()
    before = render_frame(env)
    cam = stock_camera(scenario)
    frame = render_camera(env, cam)
    assert frame.shape == (cam.screen_height, cam.screen_width, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not a constant (black-frame trap)
    assert np.array_equal(render_frame(env), before)
    assert not env.unwrapped.enable_auto_render
    env.close()


# ----------------------------------------------------------------------------- collection
def test_default_collection_is_byte_identical_to_before_cameras(tmp_path):
    config = CollectConfig(**TINY)
    assert _tiny_hash(config, tmp_path / "a") == TINY_DEFAULT_SHA256
    explicit = CollectConfig(**TINY, camera="sim")
    assert explicit.to_dict() == config.to_dict()
    assert not {"camera", "camera_scaling_range", "camera_centering_jitter"} & set(config.to_dict())


def test_camera_config_validation():
    with pytest.raises(ValueError, match="CollectConfig.camera"):
        CollectConfig(**TINY, camera="fisheye")
    for bad in ((1.2, 0.8), (0.8, float("inf")), (0.8,)):  # one rule with collect-stock's
        with pytest.raises(ValueError, match="camera_scaling_range: expected"):
            CollectConfig(**TINY, camera="stock", camera_scaling_range=bad)
    with pytest.raises(ValueError, match="camera_centering_jitter"):
        CollectConfig(**TINY, camera="stock", camera_centering_jitter=0.6)
    cfg = CollectConfig(**TINY, camera="mixed", camera_scaling_range=[0.8, 1.25])
    assert cfg.camera_scaling_range == (0.8, 1.25)
    assert CollectConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.to_dict()["camera"] == "mixed"


def test_mixed_collection_films_each_episode_with_both_cameras(tmp_path):
    sim_cfg = CollectConfig(**TINY)
    mixed_cfg = CollectConfig(**TINY, camera="mixed", camera_scaling_range=(0.8, 1.25),
                              camera_centering_jitter=0.05)  # fmt: skip
    shard = make_shards(mixed_cfg)[0]
    sim = collect_shard(sim_cfg, shard, tmp_path / "sim")
    mixed = collect_shard(mixed_cfg, shard, tmp_path / "mixed")
    own = [r for r in mixed if r.source == "highway-env"]
    stock = [r for r in mixed if r.source == "highway-env-stock"]
    assert len(own) == len(stock) == len(sim) > 0
    for a, b, c in zip(sim, own, stock, strict=True):
        assert b.clip_id == a.clip_id and c.clip_id == a.clip_id.replace("-c0", "-stock-c0")
        assert np.array_equal(load_clip(a, tmp_path / "sim"), load_clip(b, tmp_path / "mixed"))
        assert b.meta["camera"] == {"family": "sim", "frame_size": TINY["frame_size"]}
        # the same cut, the same caption, another camera
        assert (c.collision_frame, c.caption, c.label) == (a.collision_frame, a.caption, a.label)
        assert c.meta["episode_start_frame"] == a.meta["episode_start_frame"]
        cam = StockCamera.from_dict(c.meta["camera"])
        assert cam.env_id == "highway-fast-v0" and 5.5 * 0.8 <= cam.scaling <= 5.5 * 1.25
        assert load_clip(c, tmp_path / "mixed").shape == (TINY["clip_frames"], 150, 600, 3)
    assert len({json.dumps(c.meta["camera"]) for c in stock}) == 1  # one camera per episode
    assert collect_shard(mixed_cfg, shard, tmp_path / "again") == mixed  # deterministic


def test_cli_stock_collection_and_resume(tmp_path):
    from vlaad_plugin.cli import main

    tiny = {**TINY, "failure_episodes": 1, "normal_episodes": 0, "val_failure_episodes": 0}
    args = ["collect", "--preset", "smoke", "--out", str(tmp_path), "--no-progress",
            "--camera", "stock", *(f"--set={k}={json.dumps(v)}" for k, v in tiny.items())]  # fmt: skip
    assert main(args) == 0
    records = read_manifest(tmp_path / "manifest.jsonl")
    assert records and all(r.source == "highway-env-stock" for r in records)
    assert all("-stock-" in r.clip_id for r in records)
    saved = json.loads((tmp_path / "collect_config.json").read_text())
    assert saved["camera"] == "stock" and "camera_scaling_range" not in saved
    assert "stock viewer" in (tmp_path / "DATASET.md").read_text()
    assert main([*args, "--resume"]) == 0  # the same config: resumes, nothing new
    assert read_manifest(tmp_path / "manifest.jsonl") == records


# ----------------------------------------------------------------------------- preprocessing
@pytest.mark.parametrize("side", [32, 64, 128])
def test_square_frames_preprocess_exactly_as_before(side):
    pre = FramePreprocessor(64, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
    frames = torch.from_numpy(np.random.default_rng(side).integers(0, 256, (2, side, side, 3),
                                                                   dtype=np.uint8))  # fmt: skip
    x = frames.permute(0, 3, 1, 2).float()
    if side != 64:  # the rule before letterboxing: resize, then an empty centre crop
        x = F.interpolate(x, size=(64, 64), mode="bilinear", align_corners=False, antialias=True)
        x = x[:, :, 0:64, 0:64]
    expected = x * pre.scale + pre.shift
    assert torch.equal(pre(frames), expected)


def test_non_square_frames_are_letterboxed_keeping_the_ego():
    pre = FramePreprocessor(64, (0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    frame = np.full((150, 600, 3), 100, np.uint8)
    frame[60:90, 165:195] = 255  # a bright "ego" at 30 % of the width, as highway-env puts it
    x = pre(torch.from_numpy(frame)[None])[0]  # (3, 64, 64)
    assert x.shape == (3, 64, 64)
    band = float(pre.shift[0, 0, 0])  # a black pixel, normalised
    assert torch.all(x[:, :24] == band) and torch.all(x[:, 40:] == band)  # 16 rows of content
    assert x[0, 24:40].max() > 0.9 and 16 <= int(x[0, 24:40].argmax() % 64) <= 22
    tall = pre(torch.from_numpy(np.ascontiguousarray(frame.transpose(1, 0, 2)))[None])[0]
    assert torch.all(tall[:, :, :24] == band) and torch.all(tall[:, :, 40:] == band)


@settings(max_examples=40, deadline=None)
@given(
    height=st.integers(1, 12),
    width=st.integers(1, 60),
    rows=st.integers(1, 5),
    seed=st.integers(0, 2**31 - 1),
)
def test_fold_keeps_every_pixel_in_order(height, width, rows, seed):
    x = torch.from_numpy(np.random.default_rng(seed).normal(size=(2, 3, height, width)))
    y = fold(x, rows)
    piece = -(-width // rows)
    assert y.shape == (2, 3, rows * height, piece)
    unfolded = torch.cat(torch.split(y, height, dim=-2), dim=-1)  # (2, 3, H, rows·piece)
    assert torch.equal(unfolded[..., :width], x)  # lossless, left to right
    assert torch.all(unfolded[..., width:] == 0)  # only the padding is new: black


def test_fold_rows_folds_only_strips():
    assert fold_rows(150, 600) == 2  # the stock highway / merge viewer: into a 300x300 square
    assert fold_rows(64, 128) == fold_rows(128, 128) == fold_rows(600, 150) == 1
    assert fold_rows(10, 90) == 3


@settings(max_examples=10, deadline=None)
@given(side=st.integers(8, 80), seed=st.integers(0, 2**31 - 1))
def test_square_frames_are_the_same_under_both_rules(side, seed):
    frames = torch.from_numpy(
        np.random.default_rng(seed).integers(0, 256, (2, side, side, 3), dtype=np.uint8)
    )
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    boxed = FramePreprocessor(32, mean, std, "letterbox")(frames)
    assert torch.equal(FramePreprocessor(32, mean, std, "fold")(frames), boxed)


def test_folded_stock_strip_fills_the_whole_input_keeping_the_ego():
    pre = FramePreprocessor(64, (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), "fold")
    frame = np.full((150, 600, 3), 100, np.uint8)
    frame[60:90, 165:195] = 255  # the "ego" at 30 % of the width: the left half, the top row
    x = pre(torch.from_numpy(frame)[None])[0]  # (3, 64, 64)
    band = float(pre.shift[0, 0, 0])  # a black pixel, normalised
    assert not torch.any(x == band)  # no black band: the strip covers the input
    top, bottom = x[0, :32], x[0, 32:]
    assert top.max() > 0.9 and bottom.max() < 0.0  # the ego is in the top row only
    assert 35 <= int(top.max(0).values.argmax()) <= 42  # 165-195 px of 300, at 64 px
    # The rule is exactly fold-then-letterbox of the float frame.
    raw = torch.from_numpy(frame)[None].permute(0, 3, 1, 2).float()
    assert torch.equal(x[None], letterbox(fold(raw, 2), 64) * pre.scale + pre.shift)
    tall = pre(torch.from_numpy(np.ascontiguousarray(frame.transpose(1, 0, 2)))[None])[0]
    assert torch.all(tall[:, :, :24] == band) and torch.all(tall[:, :, 40:] == band)  # letterbox


def test_the_rule_is_part_of_the_checkpoint_and_the_cache_key(tmp_path):
    with pytest.raises(ValueError, match=r"ScorerConfig.wide_frames.*'crop'"):
        ScorerConfig.tiny(wide_frames="crop")
    with pytest.raises(ValueError, match="wide_frames must be one of"):
        FramePreprocessor(64, (0.5,) * 3, (0.5,) * 3, "crop")
    boxed = VLAADScorer(ScorerConfig.tiny(), seed=0)
    folded = VLAADScorer(ScorerConfig.tiny(wide_frames="fold"), seed=0)
    assert backbone_hash(boxed) != backbone_hash(folded)  # same weights, other inputs
    folded.save_pretrained(tmp_path / "s")
    loaded = VLAADScorer.from_pretrained(tmp_path / "s")
    assert loaded.config.wide_frames == loaded.preprocess.wide_frames == "fold"
    strip = np.random.default_rng(0).integers(0, 256, (1, 8, 16, 64, 3), dtype=np.uint8)
    assert torch.equal(loaded.score_clips(strip), folded.score_clips(strip))
    assert not torch.equal(boxed.score_clips(strip), folded.score_clips(strip))
    with pytest.raises(ValueError, match="trained on 'fold' frames, the config asks for"):
        build_scorer(tmp_path / "s", ScorerConfig.tiny(), seed=0)  # a scorer keeps its rule


# ----------------------------------------------------------------------------- frame stats
def _sim_and_stock(scenario: str, seed: int, count: int):
    env = make_env(scenario, seed=seed, frame_size=64, observation="none", control_hz=4,
                   frame_hz=4, simulation_hz=8)  # fmt: skip
    env.reset()
    cam = stock_camera(scenario)
    sim, stock = [], []
    for _ in range(count):
        sim.append(render_frame(env))
        stock.append(render_camera(env, cam))
        env.step(np.zeros(2, np.float32))
    env.close()
    return np.stack(sim), np.stack(stock)


@pytest.fixture(scope="module")
def mixed_scorer():
    """A tiny scorer whose checkpoint records a sim family and two stock families."""
    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0).eval()
    sim, wide, square = [], [], []
    for scenario in ("highway", "merge", "roundabout", "intersection"):
        for seed in (0, 1):
            s, st = _sim_and_stock(scenario, seed, 12)
            sim.append(s)
            (wide if st.shape[1] == 150 else square).append(st)
    clips = sim + wide + square
    windows = [clip[i : i + 8] for clip in clips for i in range(0, 5)]
    with torch.inference_mode():
        embeds = np.concatenate(
            [scorer.embed_clips(np.stack([w for w in windows if w.shape == shape])).double().numpy()
             for shape in {w.shape for w in windows}]
        )  # fmt: skip
    families = [
        ("top-down renders of vlaad_plugin.sim", np.concatenate(sim)),
        ("stock highway-env renders", np.concatenate(wide)),
        ("stock highway-env renders", np.concatenate(square)),
    ]
    scorer.frame_stats = FrameStats.measure_families(families, embeds)
    return scorer


def _warnings(token, frames, ticks=30):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t in range(ticks):
            token.step(frames[t % len(frames)])
    return [str(w.message) for w in caught if issubclass(w.category, ForeignFramesWarning)]


def test_multi_family_record_round_trips_and_says_every_family(mixed_scorer, tmp_path):
    stats = mixed_scorer.frame_stats
    assert stats.version == 2 and len(stats.families) == 3
    assert [(f.frame_height, f.frame_width) for f in stats.families] == [
        (64, 64), (150, 600), (600, 600)
    ]  # fmt: skip
    assert stats.describe() == (
        "64×64 top-down renders of vlaad_plugin.sim and 150×600 stock highway-env renders and "
        "600×600 stock highway-env renders"
    )
    assert FrameStats.from_dict(json.loads(json.dumps(stats.to_dict()))) == stats
    mixed_scorer.save_pretrained(tmp_path / "s")
    assert VLAADScorer.from_pretrained(tmp_path / "s").frame_stats == stats
    single = FrameStats.measure_families([("x", np.zeros((2, 8, 8, 3), np.uint8) + 9)])
    assert single.version == 1 and "families" not in single.to_dict()
    with pytest.raises(ValueError, match="families need version 2"):
        FrameStats.from_dict({**stats.to_dict(), "version": 1})


@pytest.mark.parametrize("scenario", ["highway", "merge", "roundabout", "intersection"])
def test_supported_renders_of_a_mixed_scorer_pass(mixed_scorer, scenario):
    sim, stock = _sim_and_stock(scenario, 9, 24)
    for frames in (sim, stock):
        token = RiskToken(mixed_scorer, frame_stride=1)
        assert _warnings(token, frames) == []
        assert token.frame_check.checks >= 9
    assert colour_scores(mixed_scorer.frame_stats, stock).max() < 6


def test_stock_envs_own_frames_pass_a_mixed_scorer(mixed_scorer, stock_highway_frames):
    assert _warnings(RiskToken(mixed_scorer, frame_stride=1), stock_highway_frames) == []


@pytest.mark.parametrize("kind", ["noise", "photo-like", "unsupported-size"])
def test_foreign_frames_still_warn_on_a_mixed_scorer(mixed_scorer, kind):
    rng = np.random.default_rng(0)
    if kind == "noise":
        frame = rng.integers(0, 256, (150, 600, 3), dtype=np.uint8)
    elif kind == "photo-like":
        yy, xx = np.mgrid[0:600, 0:600] / 599
        base = np.stack([120 + 90 * yy, 150 + 50 * np.sin(3 * xx), 80 + 70 * xx * yy], -1)
        frame = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
    else:
        frame = _sim_and_stock("intersection", 4, 1)[1][0, :300, :400].copy()
    caught = _warnings(RiskToken(mixed_scorer, frame_stride=1), [frame])
    assert len(caught) == 1
    if kind == "unsupported-size":
        assert caught[0].startswith("frames are 300×400, trained on 64×64 top-down renders")
    else:
        assert "colours differ" in caught[0]
