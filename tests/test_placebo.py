"""The placebo risk: another episode's sequence, same values, independent of the episode."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.placebo import (
    PlaceboToken,
    derangement,
    episode_slices,
    fit_length,
    placebo_assignment,
    placebo_risk,
    shuffled_schedule,
)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 60), seed=st.integers(0, 2**31 - 1))
def test_derangement_has_no_fixed_point_and_is_seeded(n, seed):
    perm = derangement(n, seed)
    assert sorted(perm.tolist()) == list(range(n))
    assert not np.any(perm == np.arange(n))
    assert np.array_equal(perm, derangement(n, seed))


def test_derangement_needs_two_and_seed_matters():
    with pytest.raises(ValueError, match="at least 2"):
        derangement(1, 0)
    assert any(not np.array_equal(derangement(10, 0), derangement(10, s)) for s in range(1, 5))


def _frames_risk(frames: np.ndarray) -> np.ndarray:
    """A stand-in scorer: each row's risk is a function of its own frame."""
    return (frames.reshape(len(frames), -1).mean(axis=1) / 255.0).astype(np.float32)


@st.composite
def datasets(draw, equal: bool):
    n_ep = draw(st.integers(2, 8))
    lengths = (
        [draw(st.integers(1, 9))] * n_ep
        if equal
        else draw(st.lists(st.integers(1, 9), min_size=n_ep, max_size=n_ep))
    )
    episode = np.repeat(np.arange(n_ep), lengths)
    rng = np.random.default_rng(draw(st.integers(0, 1000)))
    frames = rng.integers(0, 256, (len(episode), 4, 4, 3), dtype=np.uint8)
    return frames, episode, draw(st.integers(0, 10_000))


@settings(max_examples=40, deadline=None)
@given(data=datasets(equal=True))
def test_no_episode_gets_its_own_and_the_multiset_is_kept(data):
    frames, episode, seed = data
    risk = _frames_risk(frames)
    placebo = placebo_risk(risk, episode, seed)
    assert sorted(placebo.tolist()) == sorted(risk.tolist())
    donors = placebo_assignment(sorted(set(episode.tolist())), seed)
    for e, rows in episode_slices(episode).items():
        assert donors[e] != e
        donor_rows = episode_slices(episode)[donors[e]]
        assert np.array_equal(placebo[rows], risk[donor_rows])
    assert np.array_equal(placebo, placebo_risk(risk, episode, seed))  # deterministic


@settings(max_examples=40, deadline=None)
@given(data=datasets(equal=False), which=st.integers(0, 7))
def test_independent_of_the_episodes_own_frames(data, which):
    frames, episode, seed = data
    target = which % (int(episode.max()) + 1)
    placebo = placebo_risk(_frames_risk(frames), episode, seed)
    changed = frames.copy()
    changed[episode == target] = 255 - changed[episode == target]
    again = placebo_risk(_frames_risk(changed), episode, seed)
    rows = episode == target
    assert np.array_equal(placebo[rows], again[rows])
    # Every placebo value is one of the donor's values (lengths may differ).
    risk = _frames_risk(frames)
    donors = placebo_assignment(sorted(set(episode.tolist())), seed)
    slices = episode_slices(episode)
    for e, sl in slices.items():
        assert set(placebo[sl].tolist()) <= set(risk[slices[donors[e]]].tolist())


def test_fit_length_and_slices():
    assert fit_length([1, 2, 3, 4], 2).tolist() == [1, 3]
    assert fit_length([1, 2], 4).tolist() == [1, 1, 2, 2]
    assert fit_length([5, 6, 7], 3).tolist() == [5, 6, 7]
    with pytest.raises(ValueError, match="contiguous"):
        episode_slices(np.array([0, 1, 0]))
    with pytest.raises(ValueError, match="distinct"):
        placebo_assignment([1, 1, 2], 0)


class _Env:
    def __init__(self, seed):
        self.last_seed = seed


def test_placebo_token_replays_the_donor_trace_and_holds_the_last_value():
    token = PlaceboToken({11: [0.1, 0.2], 12: [0.7]})
    with pytest.raises(RuntimeError, match="no env bound"):
        token.step()
    token.bind(_Env(11))
    token.reset()
    assert [token.step(None) for _ in range(4)] == pytest.approx([0.1, 0.2, 0.2, 0.2])
    token.bind(_Env(12))
    token.reset()
    assert token.step() == pytest.approx(0.7)
    token.bind(_Env(13))
    token.reset()
    with pytest.raises(KeyError, match="no donor trace"):
        token.step()
    assert token.ready and token.stats["ticks"] == 5


@st.composite
def _episode_intervals(draw):
    """An episode length and non-overlapping [start, end) engagements within it."""
    n = draw(st.integers(0, 300))
    cuts = sorted(draw(st.lists(st.integers(0, n), max_size=12)))
    pairs = [(a, b) for a, b in zip(cuts[::2], cuts[1::2], strict=False) if b > a]
    return n, pairs


@settings(max_examples=80, deadline=None)
@given(_episode_intervals(), st.integers(0, 2**31 - 1), st.randoms(use_true_random=False))
def test_shuffled_schedule_keeps_the_engaged_ticks_and_not_their_times(episode, seed, rnd):
    from vlaad_plugin.adapters.shield import ShieldedRisk
    from vlaad_plugin.shield import RiskShield

    n, intervals = episode
    out = shuffled_schedule(intervals, n, seed)
    assert out.shape == (n + 1,) and out.dtype == np.float32 and out[-1] == 0.0
    assert set(np.unique(out)) <= {0.0, 1.0}
    assert int(out.sum()) == sum(b - a for a, b in intervals)  # as many overrides, same budget
    # where the intervals were does not matter: the same lengths elsewhere, same schedule
    lengths = [b - a for a, b in intervals]
    rnd.shuffle(lengths)
    t, moved = 0, []
    for length in lengths:
        moved.append((t, t + length))
        t += length
    assert np.array_equal(shuffled_schedule(moved, n, seed), out)
    assert np.array_equal(shuffled_schedule(intervals, n, seed), out)  # seeded
    # replayed behind a shield that holds one tick, it overrides exactly the scheduled ticks
    token = PlaceboToken({0: out}, key=lambda env: 0).bind(object())
    risk = ShieldedRisk(token, RiskShield(threshold=0.5, min_hold_ticks=1))
    risk.reset()
    engaged = np.zeros(n + 5, dtype=np.float32)
    for k in range(n + 5):
        risk.step()
        engaged[k] = risk.shield.engaged
    assert np.array_equal(engaged[: n + 1], out) and not engaged[n:].any()


def test_shuffled_schedule_refuses_bad_intervals():
    assert shuffled_schedule([], 0, 1).tolist() == [0.0]
    for bad, n in (([[3, 2]], 5), ([[0, 6]], 5), ([[0, 3], [2, 4]], 5), ([[-1, 2]], 5)):
        with pytest.raises(ValueError, match="non-overlapping"):
            shuffled_schedule(bad, n, 0)
    with pytest.raises(ValueError, match="n_ticks"):
        shuffled_schedule([], -1, 0)
    differ = {shuffled_schedule([[0, 5], [10, 12]], 60, s).tobytes() for s in range(8)}
    assert len(differ) > 1  # the seed moves the engagements
