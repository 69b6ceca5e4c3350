"""RiskToken: causality, cache == recompute, batch == loop, exact counts, bad input.

Every test runs on both backends: the torch scorer and the ONNX Runtime export of the same tiny
scorer (`RiskToken.from_onnx`), so the ONNX-backed token has the same properties.
"""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
from vlaad_plugin.windows import causal_window, make_snippets, snippet_starts

SIZE = 16  # frames are upscaled to the tiny backbone's 64 px: small inputs keep examples fast


def tiny_onnx(tmp_path_factory, torch_scorer) -> Path:
    """The tiny scorer's ONNX export for SIZE x SIZE frames, made once per test session.

    tests/test_export.py uses the same cache path with the same scorer (tiny, seed 0).
    """
    path = tmp_path_factory.getbasetemp() / "vlaad-onnx-cache" / f"tiny_seed0_{SIZE}px.onnx"
    if not path.is_file():
        torch_scorer.export_onnx(path, frame_size=SIZE)
    return path


class OnnxUnderTest:
    """The ONNX export seen through the scorer interface these tests use."""

    backend_name = "onnx"

    def __init__(self, path: Path) -> None:
        from vlaad_plugin.export.runtime import OnnxScorer, OnnxTokenBackend

        self.path = path
        self.backend = OnnxTokenBackend(path, intra_op_num_threads=1)
        self.reference = OnnxScorer(path, intra_op_num_threads=1)  # the whole uint8 graph

    def token_backend(self):
        return self.backend

    def score_clips(self, clips) -> torch.Tensor:
        return torch.from_numpy(self.reference.score_clips(clips))


@pytest.fixture(scope="module")
def torch_scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0).eval()


@pytest.fixture(scope="module", params=["torch", "onnx"])
def scorer(request, torch_scorer, tmp_path_factory):
    if request.param == "torch":
        return torch_scorer
    return OnnxUnderTest(tiny_onnx(tmp_path_factory, torch_scorer))


def is_onnx(scorer) -> bool:
    return isinstance(scorer, OnnxUnderTest)


@st.composite
def episodes(draw, max_ticks=24, max_streams=3):
    """A random multi-stream tick sequence with per-stream resets."""
    ticks = draw(st.integers(1, max_ticks))
    streams = draw(st.integers(1, max_streams))
    stride = draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**31 - 1))
    resets = draw(
        st.lists(st.tuples(st.integers(1, ticks), st.integers(0, streams - 1)), max_size=3)
    )
    frames = np.random.default_rng(seed).integers(
        0, 256, (ticks, streams, SIZE, SIZE, 3), dtype=np.uint8
    )
    return frames, stride, {(t, s) for t, s in resets if t < ticks}


def run(token, frames, resets):
    out = []
    for t in range(len(frames)):
        if any((t, s) in resets for s in range(frames.shape[1])):
            token.reset(streams=[s for s in range(frames.shape[1]) if (t, s) in resets])
        out.append(token.step(frames[t]).copy())
    return np.stack(out)  # (ticks, streams)


@settings(max_examples=25, deadline=None)
@given(episodes(), st.integers(0, 23), st.integers(0, 2**31 - 1))
def test_causality_future_frames_never_change_past_tokens(scorer, episode, cut, seed):
    frames, stride, resets = episode
    cut = min(cut, len(frames) - 1)
    other = frames.copy()
    other[cut + 1 :] = np.random.default_rng(seed).integers(
        0, 256, other[cut + 1 :].shape, dtype=np.uint8
    )
    a = run(RiskToken(scorer, frame_stride=stride), frames, resets)
    b = run(RiskToken(scorer, frame_stride=stride), other, resets)
    assert np.array_equal(a[: cut + 1], b[: cut + 1])


@settings(max_examples=20, deadline=None)
@given(episodes())
def test_cached_token_equals_recomputation_from_scratch(scorer, episode):
    frames, stride, resets = episode
    token = RiskToken(scorer, frame_stride=stride)
    uncached = RiskToken(scorer, frame_stride=stride, cache=False)
    history = [[] for _ in range(frames.shape[1])]
    since_reset = [0] * frames.shape[1]
    for t in range(len(frames)):
        restart = [s for s in range(frames.shape[1]) if (t, s) in resets]
        if restart:
            token.reset(streams=restart)
            uncached.reset(streams=restart)
            for s in restart:
                history[s], since_reset[s] = [], 0
        got = token.step(frames[t])
        np.testing.assert_allclose(uncached.step(frames[t]), got, rtol=0, atol=1e-6)
        for s in range(frames.shape[1]):
            if since_reset[s] % stride == 0:
                history[s].append(frames[t, s])
            since_reset[s] += 1
            window = causal_window(np.stack(history[s]), 8)
            expected = torch.sigmoid(scorer.score_clips(window[None])).item()
            assert abs(got[s] - expected) <= 1e-6
            assert token.ready[s] == (len(history[s]) >= 8)


@settings(max_examples=15, deadline=None)
@given(episodes(max_streams=4))
def test_batched_streams_equal_separate_tokens(scorer, episode):
    frames, stride, resets = episode
    batched = run(RiskToken(scorer, frame_stride=stride), frames, resets)
    for s in range(frames.shape[1]):
        alone = run(
            RiskToken(scorer, frame_stride=stride),
            frames[:, s : s + 1],
            {(t, 0) for t, r in resets if r == s},
        )
        np.testing.assert_allclose(batched[:, s], alone[:, 0], rtol=0, atol=1e-6)


@settings(max_examples=20, deadline=None)
@given(ticks=st.integers(1, 40), stride=st.integers(1, 7), streams=st.integers(1, 3))
def test_exact_counts(scorer, ticks, stride, streams):
    token = RiskToken(scorer, frame_stride=stride)
    frame = np.zeros((streams, SIZE, SIZE, 3), np.uint8)
    for _ in range(ticks):
        token.step(frame)
    arrivals = math.ceil(ticks / stride)
    assert token.stats == {
        "ticks": ticks,
        "stream_ticks": ticks * streams,
        "backbone_calls": arrivals * streams,
        "forward_passes": arrivals,
        "frames_preprocessed": arrivals * streams,
    }


def test_uncached_counts_every_tick(scorer):
    token = RiskToken(scorer, frame_stride=5, cache=False)
    for _ in range(10):
        token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
    assert token.stats["backbone_calls"] == 10 and token.stats["frames_preprocessed"] == 80


def test_save_load_gives_identical_tokens(tmp_path, scorer):
    frames = np.random.default_rng(5).integers(0, 256, (12, 2, SIZE, SIZE, 3), dtype=np.uint8)
    a = run(RiskToken(scorer, frame_stride=2), frames, set())
    if is_onnx(scorer):  # the ONNX file is the saved form: loading it again gives the same token
        b = run(RiskToken.from_onnx(scorer.path, frame_stride=2), frames, set())
    else:
        scorer.save_pretrained(tmp_path)
        b = run(RiskToken.from_pretrained(tmp_path, frame_stride=2), frames, set())
    assert np.array_equal(a, b)


def test_single_frame_returns_float_and_tensor_form(scorer):
    token = RiskToken(scorer)
    p = token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
    assert isinstance(p, float) and 0.0 < p < 1.0
    tensor = token.as_tensor()
    assert (
        tensor.shape == (1, 1)
        and tensor.dtype == torch.float32
        and tensor.item() == pytest.approx(p)
    )
    assert token.logit.shape == (1,) and not token.ready[0]
    token.step(torch.zeros((SIZE, SIZE, 3), dtype=torch.uint8))  # torch input too
    for _ in range(3):
        assert isinstance(token.step(None), float)  # no frame due: the cached value, still a float


def test_step_none_on_ticks_without_frames(scorer):
    token = RiskToken(scorer, frame_stride=3)
    with pytest.raises(ValueError, match=r"the first step after reset\(\) needs frames: got None"):
        token.step(None)
    first = token.step(np.zeros((2, SIZE, SIZE, 3), np.uint8))
    assert not token.needs_frame.any()
    assert np.array_equal(token.step(None), first)
    token.step(None)
    with pytest.raises(ValueError, match=r"streams \[0, 1\] take a frame at this tick"):
        token.step(None)


def test_reset_one_stream_restarts_only_that_stream(scorer):
    token = RiskToken(scorer, frame_stride=1)
    rng = np.random.default_rng(6)
    for _ in range(9):
        token.step(rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8))
    assert token.ready.all()
    token.reset(streams=[1])
    assert token.ready.tolist() == [True, False] and np.isnan(token.logit[1])
    token.step(rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8))
    assert token.ready.tolist() == [True, False] and np.isfinite(token.logit).all()


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (
            {"buffer_size": 4},
            ValueError,
            r"buffer_size must equal the backbone's num_frames \(8\).*got buffer_size=4",
        ),
        ({"frame_stride": 0}, ValueError, "frame_stride must be an int >= 1, got 0"),
        ({"buffer_size": 8.0}, TypeError, "buffer_size must be an int, got float"),
    ],
)
def test_bad_construction(scorer, kwargs, error, message):
    with pytest.raises(error, match=message):
        RiskToken(scorer, **kwargs)


def test_not_a_scorer():
    with pytest.raises(
        TypeError, match="RiskToken needs a VLAADScorer or a token backend; str has no 'num_frames'"
    ):
        RiskToken("model.onnx")


@pytest.mark.parametrize(
    ("frames", "error", "message"),
    [
        (
            np.zeros((SIZE, SIZE, 3), np.float32),
            TypeError,
            r"got float32 in \[0, 1\] — already normalised\?",
        ),
        (np.full((SIZE, SIZE, 3), np.inf, np.float64), TypeError, "contains NaN/inf"),
        (np.zeros((SIZE, SIZE), np.uint8), ValueError, r"got shape \(16, 16\) \(2 dims\)"),
        (
            np.zeros((SIZE, SIZE, 4), np.uint8),
            ValueError,
            r"must have 3 channels last .* got shape \(16, 16, 4\)",
        ),
        (np.zeros((2, 3, SIZE, SIZE), np.uint8), ValueError, "channels-first"),
    ],
)
def test_bad_frames(scorer, frames, error, message):
    with pytest.raises(error, match=message):
        RiskToken(scorer).step(frames)


def test_stream_count_and_size_changes_need_reset(scorer):
    token = RiskToken(scorer, frame_stride=1)
    token.step(np.zeros((2, SIZE, SIZE, 3), np.uint8))
    with pytest.raises(
        ValueError, match=r"got frames for 3 streams, but this token has 2; call reset\(\)"
    ):
        token.step(np.zeros((3, SIZE, SIZE, 3), np.uint8))
    with pytest.raises(
        ValueError,
        match=r"frame size changed mid-stream: expected \(16, 16, 3\), got \(20, 16, 3\)",
    ):
        token.step(np.zeros((2, 20, SIZE, 3), np.uint8))
    with pytest.raises(ValueError, match=r"streams must be indices in \[0, 1\], got \[2\]"):
        token.reset(streams=[2])
    token.reset()
    if is_onnx(scorer):  # an ONNX graph is exported for one frame size: a clear error instead
        with pytest.raises(
            ValueError, match=r"frames must be 16x16 \(H x W, the frame size .* got 20x16"
        ):
            token.step(np.zeros((3, 20, SIZE, 3), np.uint8))
        assert token.step(np.zeros((3, SIZE, SIZE, 3), np.uint8)).shape == (3,)
    else:
        assert token.step(np.zeros((3, 20, SIZE, 3), np.uint8)).shape == (3,)


def test_windows_helpers():
    frames = np.arange(10)
    assert causal_window(frames[:3], 5).tolist() == [0, 0, 0, 1, 2]
    assert causal_window(frames, 4).tolist() == [6, 7, 8, 9]
    assert snippet_starts(10, 4, 3).tolist() == [0, 3, 6]
    assert snippet_starts(11, 4, 3).tolist() == [0, 3, 6, 7]
    assert make_snippets(frames, 4, 3)[-1].tolist() == [6, 7, 8, 9]
    with pytest.raises(
        ValueError, match="a clip of 3 frames is shorter than one snippet of 4 frames"
    ):
        snippet_starts(3, 4, 1)
