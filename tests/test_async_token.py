"""RiskToken(asynchronous=True): causality and the age bound under random scoring delays, equality
with the synchronous token, resets, faults in the worker, close().

The reference for every async value is the synchronous token: a score of age `a` returned at tick
t must be, bitwise, the synchronous token's value at tick `t - a` (the tick that frame arrived),
which is causal by the synchronous token's own property tests.
"""

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_token import SIZE
from test_token import episodes as token_episodes

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
from vlaad_plugin.token_async import WorkerFailed


@pytest.fixture(scope="module")
def scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0).eval()


class DelayedBackend:
    """The scorer's torch backend, with a drawn sleep before every `score` (a slow backbone)."""

    def __init__(self, scorer, delays_s, fail_at=None, error=None) -> None:
        self.inner = scorer.token_backend()
        self.num_frames = self.inner.num_frames
        self.delays_s = list(delays_s) or [0.0]
        self.fail_at, self.error = fail_at, error
        self.calls = 0
        self.threads: set[str] = set()

    def prepare(self, frames):
        return self.inner.prepare(frames)

    def zeros(self, shape, like):
        return self.inner.zeros(shape, like)

    def index(self, array):
        return self.inner.index(array)

    def score(self, windows):
        self.threads.add(threading.current_thread().name)
        call, self.calls = self.calls, self.calls + 1
        time.sleep(self.delays_s[call % len(self.delays_s)])
        if self.fail_at is not None and call >= self.fail_at:
            raise self.error
        return self.inner.score(windows)


@st.composite
def episodes(draw, max_ticks=20, max_streams=3):
    """test_token's random episodes (frames, stride, per-stream resets), plus scoring delays
    (0-30 ms, cycled over the backend's calls)."""
    frames, stride, resets = draw(token_episodes(max_ticks, max_streams))
    delays = draw(st.lists(st.sampled_from([0.0, 0.001, 0.005, 0.03]), min_size=1, max_size=6))
    return frames, stride, resets, delays


def run(token, frames, resets, tick_s=0.0):
    """Per-tick probabilities and ages `(ticks, streams)`; `tick_s` sleeps between ticks."""
    probs, ages, stale = [], [], []
    for t in range(len(frames)):
        restart = [s for s in range(frames.shape[1]) if (t, s) in resets]
        if restart:
            token.reset(streams=restart)
        probs.append(np.array(token.step(frames[t]), dtype=np.float32).reshape(-1))
        ages.append(token.age)
        stale.append(token.stale)
        time.sleep(tick_s)
    return np.stack(probs), np.stack(ages), np.stack(stale)


def last_resets(resets, ticks, streams):
    """`(ticks, streams)`: the tick of each stream's latest reset at or before t (0 at start)."""
    out = np.zeros((ticks, streams), dtype=np.int64)
    for t in range(ticks):
        for s in range(streams):
            out[t, s] = t if (t, s) in resets else (out[t - 1, s] if t else 0)
    return out


def check_against_sync(probs, ages, sync, sync_ages, resets):
    """Every returned score is the sync token's value at the arrival tick of its newest frame."""
    ticks, streams = probs.shape
    since = last_resets(resets, ticks, streams)
    for t in range(ticks):
        for s in range(streams):
            age = ages[t, s]
            if age < 0:
                assert np.isnan(probs[t, s])
                continue
            arrival = t - age
            assert since[t, s] <= arrival <= t  # causal, and never the previous episode's score
            assert sync_ages[arrival, s] == 0  # a frame of stream s arrived at that tick
            assert probs[t, s] == sync[arrival, s]


@settings(max_examples=25, deadline=None)
@given(episodes(), st.integers(0, 6), st.sampled_from([0.0, 0.002]))
def test_causal_bounded_and_equal_to_sync_under_random_delays(scorer, episode, slack, tick_s):
    frames, stride, resets, delays = episode
    max_age = stride - 1 + slack
    sync, sync_ages, _ = run(RiskToken(scorer, frame_stride=stride), frames, resets)
    backend = DelayedBackend(scorer, delays)
    token = RiskToken(backend, frame_stride=stride, asynchronous=True, max_age=max_age)
    with token:
        probs, ages, stale = run(token, frames, resets, tick_s)
    assert ((ages >= 0) & (ages <= max_age)).all()  # on_stale="wait": always within the bound
    assert not stale.any()
    check_against_sync(probs, ages, sync, sync_ages, resets)
    assert backend.threads == {"vlaad-risk-token"}  # the backbone never ran on the caller's thread


@settings(max_examples=20, deadline=None)
@given(episodes(), st.integers(0, 3))
def test_stale_mode_returns_at_once_and_flags(scorer, episode, slack):
    frames, stride, resets, delays = episode
    max_age = stride - 1 + slack
    sync, sync_ages, _ = run(RiskToken(scorer, frame_stride=stride), frames, resets)
    backend = DelayedBackend(scorer, delays)
    with RiskToken(
        backend, frame_stride=stride, asynchronous=True, max_age=max_age, on_stale="stale"
    ) as token:
        probs, ages, stale = run(token, frames, resets)
    assert np.array_equal(stale, (ages < 0) | (ages > max_age))
    check_against_sync(probs, ages, sync, sync_ages, resets)


@settings(max_examples=15, deadline=None)
@given(episodes())
def test_tightest_bound_is_the_synchronous_token(scorer, episode):
    """max_age = frame_stride - 1 waits for every frame: bitwise the synchronous values."""
    frames, stride, resets, delays = episode
    reference = RiskToken(scorer, frame_stride=stride)
    sync, sync_ages, _ = run(reference, frames, resets)
    backend = DelayedBackend(scorer, delays)
    with RiskToken(backend, frame_stride=stride, asynchronous=True, max_age=stride - 1) as token:
        probs, ages, _ = run(token, frames, resets)
    assert token.stats == reference.stats
    assert np.array_equal(probs, sync) and np.array_equal(ages, sync_ages)


def test_caught_up_score_equals_sync(scorer):
    frames = np.random.default_rng(3).integers(0, 256, (11, 2, SIZE, SIZE, 3), dtype=np.uint8)
    sync = RiskToken(scorer, frame_stride=5)
    slow_third = DelayedBackend(scorer, [0.0, 0.0, 0.5])  # the frame of tick 10 takes 0.5 s
    with RiskToken(slow_third, frame_stride=5, asynchronous=True) as token:
        for frame in frames:
            expected, got = sync.step(frame), token.step(frame)
        assert token.age.tolist() == [5, 5]  # tick 10 took a frame: the returned score is tick 5's
        time.sleep(1.0)
        token.step(None)  # tick 11 (no frame): the worker has caught up
        assert token.age.tolist() == [1, 1]
        assert np.array_equal(token.probability, sync.step(None))
    assert got.shape == expected.shape == (2,)


def test_sync_token_age_and_close_are_trivial(scorer):
    token = RiskToken(scorer, frame_stride=3)
    ages = []
    for _ in range(7):
        token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
        ages.append(int(token.age[0]))
    assert ages == [0, 1, 2, 0, 1, 2, 0] and not token.stale.any()
    token.reset(streams=[0])
    assert token.age.tolist() == [-1]
    with token:
        pass
    token.close()
    token.step(np.zeros((SIZE, SIZE, 3), np.uint8))  # nothing to stop: still usable


def test_full_reset_drops_queued_work_and_may_change_streams(scorer):
    backend = DelayedBackend(scorer, [0.02])
    with RiskToken(backend, frame_stride=1, asynchronous=True, max_age=3) as token:
        for _ in range(3):
            token.step(np.zeros((2, SIZE, SIZE, 3), np.uint8))
        token.reset()
        frame = np.random.default_rng(0).integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)
        p = token.step(frame)  # the first step after a reset waits for its own score
        assert p.shape == (3,) and token.age.tolist() == [0, 0, 0]
        assert np.array_equal(p, RiskToken(scorer, frame_stride=1).step(frame))


def test_per_stream_reset_never_returns_the_old_episode(scorer):
    rng = np.random.default_rng(1)
    backend = DelayedBackend(scorer, [0.0, 0.0, 1.0])  # the first frame after the reset: 1 s
    with RiskToken(
        backend, frame_stride=2, asynchronous=True, max_age=1, on_stale="stale"
    ) as token:
        for _ in range(4):
            token.step(rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8))
        time.sleep(0.2)
        token.reset(streams=[1])
        token.step(rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8))
        assert token.age[1] == -1 and token.stale[1] and np.isnan(token.probability[1])
        assert token.age[0] >= 0 and np.isfinite(token.probability[0])


@pytest.mark.parametrize(
    "error",
    [RuntimeError("backbone exploded"), SystemExit(3), ValueError("bad")],
    ids=["raises", "dies", "value"],
)
@pytest.mark.parametrize("on_stale", ["wait", "stale"])
def test_worker_failure_surfaces_on_the_next_step(scorer, error, on_stale):
    backend = DelayedBackend(scorer, [0.0], fail_at=2, error=error)
    token = RiskToken(backend, frame_stride=1, asynchronous=True, max_age=2, on_stale=on_stale)
    frame = np.zeros((SIZE, SIZE, 3), np.uint8)
    with pytest.raises(WorkerFailed, match="the RiskToken scoring worker failed") as info:
        for _ in range(200):
            token.step(frame)
            time.sleep(0.005)
    assert info.value.__cause__ is error
    for _ in range(2):  # and on every later step: never a silent stale value
        with pytest.raises(WorkerFailed):
            token.step(frame)
    token.close()
    token.close()


def test_a_worker_that_fails_at_once_fails_the_first_waiting_step(scorer):
    backend = DelayedBackend(scorer, [0.0], fail_at=0, error=RuntimeError("no model"))
    token = RiskToken(backend, asynchronous=True)
    with token, pytest.raises(WorkerFailed, match="RuntimeError\\('no model'\\)"):
        token.step(np.zeros((SIZE, SIZE, 3), np.uint8))


def test_non_finite_logit_in_the_worker_is_an_error(scorer):
    class NanBackend(DelayedBackend):
        def score(self, windows):
            return np.full(len(windows), np.nan)

    token = RiskToken(NanBackend(scorer, [0.0]), asynchronous=True)
    with token, pytest.raises(WorkerFailed) as info:
        token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
    assert "non-finite logit" in str(info.value.__cause__)


def test_close_is_idempotent_and_final(scorer):
    token = RiskToken(scorer, asynchronous=True)
    token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
    token.close()
    token.close()
    with pytest.raises(RuntimeError, match="this RiskToken is closed"):
        token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
    with RiskToken(scorer, asynchronous=True) as other:
        other.step(np.zeros((SIZE, SIZE, 3), np.uint8))
    with pytest.raises(RuntimeError, match="closed"):
        other.step(np.zeros((SIZE, SIZE, 3), np.uint8))


def test_bad_input_is_raised_on_the_calling_thread(scorer):
    with RiskToken(scorer, asynchronous=True) as token:
        with pytest.raises(TypeError, match="already normalised"):
            token.step(np.zeros((SIZE, SIZE, 3), np.float32))
        token.step(np.zeros((SIZE, SIZE, 3), np.uint8))  # the worker is unaffected


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"max_age": 3}, ValueError, r"max_age must be >= frame_stride - 1 = 4 .* got 3"),
        ({"max_age": 2.0}, TypeError, "max_age must be an int"),
        ({"on_stale": "skip"}, ValueError, r"on_stale must be one of \['wait', 'stale'\]"),
        ({"cache": False}, ValueError, "asynchronous=True needs cache=True"),
    ],
)
def test_bad_async_options(scorer, kwargs, error, message):
    with pytest.raises(error, match=message):
        RiskToken(scorer, frame_stride=5, asynchronous=True, **kwargs)
    with pytest.raises(TypeError, match="asynchronous must be a bool"):
        RiskToken(scorer, asynchronous=1)


def test_onnx_token_runs_asynchronously(scorer, tmp_path):
    path = tmp_path / "tiny.onnx"
    scorer.export_onnx(path, frame_size=SIZE)
    frames = np.random.default_rng(2).integers(0, 256, (6, 2, SIZE, SIZE, 3), dtype=np.uint8)
    sync = RiskToken.from_onnx(path, frame_stride=2, intra_op_num_threads=1)
    token = RiskToken.from_onnx(
        path, frame_stride=2, asynchronous=True, max_age=1, intra_op_num_threads=1
    )
    with token:
        for frame in frames:
            assert np.array_equal(token.step(frame), sync.step(frame))
