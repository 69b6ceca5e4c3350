"""The placebo risk: the VLAAD-MIL risk with its information removed and its distribution kept.

Each episode gets the risk sequence of a *different* episode: a fixed derangement (a permutation
without fixed points; Sattolo's algorithm gives a single cycle) drawn from ``seed`` over the
episodes' order, so the assignment depends only on how many episodes there are, their order and
the seed, never on an episode's frames or risk. The ``finetune_placebo`` row trains on it (the
fine-tuning set's episodes) and drives with it (the evaluation episodes, `PlaceboToken`): a
control for "one more input and a few more parameters".

Episodes of different lengths: the donor's sequence is resampled to the recipient's length by
nearest index (``donor[floor(k * len_donor / len_recipient)]``), which keeps its temporal shape
and takes only its values; with equal lengths it is the donor's sequence itself, so the multiset
of all values is exactly preserved.

The shield's placebo is a timing placebo (`shuffled_schedule`): a shield row's own engagements
in an episode, the same lengths, moved to random times within the episode; replayed through
`PlaceboToken` it overrides as much as the shield did, only not when its risk said so.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "PlaceboToken",
    "derangement",
    "episode_slices",
    "fit_length",
    "placebo_assignment",
    "placebo_risk",
    "shuffled_schedule",
]


def derangement(n: int, seed: int) -> np.ndarray:
    """A seeded permutation of ``range(n)`` with no fixed point (Sattolo's cycle), ``n >= 2``."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
        raise ValueError(f"a derangement needs at least 2 episodes, got {n!r}")
    rng = np.random.default_rng([int(seed), 0x91ACEB0])
    perm = np.arange(n)
    for i in range(n - 1, 0, -1):
        j = int(rng.integers(i))  # j < i: Sattolo (a single n-cycle, so perm[i] != i)
        perm[i], perm[j] = perm[j], perm[i]
    return perm


def placebo_assignment(keys: Sequence[Hashable], seed: int) -> dict[Hashable, Hashable]:
    """``{recipient: donor}`` over ``keys`` (in their order): every key gets another key."""
    keys = list(keys)
    if len(set(keys)) != len(keys):
        raise ValueError("placebo_assignment expected distinct episode keys, got duplicates")
    perm = derangement(len(keys), seed)
    return {keys[i]: keys[int(perm[i])] for i in range(len(keys))}


def fit_length(sequence: Sequence[float] | np.ndarray, length: int) -> np.ndarray:
    """``sequence`` resampled to ``length`` values by nearest index (float32)."""
    seq = np.asarray(sequence, dtype=np.float32).reshape(-1)
    if seq.size == 0:
        raise ValueError("fit_length expected a non-empty donor sequence")
    idx = (np.arange(length) * seq.size) // max(length, 1)
    return seq[idx]


def episode_slices(episode: np.ndarray) -> dict[int, slice]:
    """``{episode id: rows}`` of a column whose rows are grouped by episode (contiguous)."""
    episode = np.asarray(episode).reshape(-1)
    out: dict[int, slice] = {}
    if episode.size == 0:
        return out
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    ends = np.r_[starts[1:], episode.size]
    for s, e in zip(starts, ends, strict=True):
        key = int(episode[s])
        if key in out:
            raise ValueError(f"episode {key}'s rows are not contiguous")
        out[key] = slice(int(s), int(e))
    return out


def placebo_risk(risk: np.ndarray, episode: np.ndarray, seed: int) -> np.ndarray:
    """The placebo of a fine-tuning set: each episode's rows get another episode's risk.

    Args:
        risk: ``(N,)`` the real (VLAAD-MIL) risk of every row.
        episode: ``(N,)`` episode id of every row (rows grouped by episode).
        seed: the derangement's seed.

    Returns:
        ``(N,)`` float32: rows of episode ``e`` hold `fit_length` of the donor episode's risk.
    """
    risk = np.asarray(risk, dtype=np.float32).reshape(-1)
    episode = np.asarray(episode).reshape(-1)
    if risk.shape != episode.shape:
        raise ValueError(f"risk {risk.shape} and episode {episode.shape} must match")
    slices = episode_slices(episode)
    donors = placebo_assignment(list(slices), seed)
    out = np.empty_like(risk)
    for recipient, rows in slices.items():
        out[rows] = fit_length(risk[slices[donors[recipient]]], rows.stop - rows.start)
    return out


def shuffled_schedule(intervals: Sequence[Sequence[int]], n_ticks: int, seed: int) -> np.ndarray:
    """An episode's engagements at random times: the shield's timing placebo.

    The ``[start, end)`` intervals' lengths are kept, their order is shuffled and the free ticks
    are split into random gaps around them (at sorted uniform cut points), all seeded by
    ``seed`` and independent of where the intervals were.

    Args:
        intervals: ``[[start, end), ...]`` non-overlapping engaged ticks within ``n_ticks``.
        n_ticks: the episode's length in ticks.
        seed: the shuffle's seed (e.g. the episode's reset seed).

    Returns:
        ``(n_ticks + 1,)`` float32, 1.0 on the engaged ticks, 0.0 elsewhere; the last entry is 0,
        so a `PlaceboToken` replaying it stays at 0 past the episode's length.
    """
    if isinstance(n_ticks, bool) or not isinstance(n_ticks, int | np.integer) or n_ticks < 0:
        raise ValueError(f"shuffled_schedule: n_ticks must be an int >= 0, got {n_ticks!r}")
    lengths = []
    taken = np.zeros(int(n_ticks), dtype=bool)
    for iv in intervals:
        start, end = (int(v) for v in iv)
        if not 0 <= start < end <= n_ticks or taken[start:end].any():
            raise ValueError(
                f"shuffled_schedule: expected non-overlapping [start, end) within "
                f"[0, {n_ticks}], got {list(intervals)}"
            )
        taken[start:end] = True
        lengths.append(end - start)
    lengths.sort()  # only the multiset of lengths counts, not the intervals' order or times
    rng = np.random.default_rng([int(seed), 0x5C4ED])
    order = rng.permutation(len(lengths))
    free = int(n_ticks) - sum(lengths)
    cuts = np.sort(rng.integers(0, free + 1, size=len(lengths)))  # (k,) gap boundaries
    gaps = np.diff(np.r_[0, cuts])  # (k,) the free ticks before each interval
    out = np.zeros(int(n_ticks) + 1, dtype=np.float32)
    t = 0
    for gap, k in zip(gaps, order, strict=True):
        t += int(gap)
        out[t : t + lengths[k]] = 1.0
        t += lengths[k]
    return out


class PlaceboToken:
    """Replays a donor risk trace per episode behind the `RiskToken` surface.

    Args:
        traces: ``{episode key: per-tick risks}``: the trace each evaluation episode replays (the
            donors already assigned, e.g. ``{k: real[assignment[k]] for k in keys}``).
        key: ``key(env) -> episode key`` of the bound env (default: the env's reset seed,
            ``env.last_seed``, which `vlaad_plugin.closedloop.routes.episode_seed` makes unique
            per route and evaluation seed).

    ``bind(env)`` before the agent acts (as `vlaad_plugin.sim.oracle.OracleToken`); tick ``k`` of
    an episode returns the trace's value ``k``, the last one once the trace has run out.
    """

    def __init__(self, traces: Mapping[Any, Sequence[float]], key: Any = None) -> None:
        self.traces = {k: np.asarray(v, dtype=np.float32).reshape(-1) for k, v in traces.items()}
        empty = [k for k, v in self.traces.items() if v.size == 0]
        if empty:
            raise ValueError(f"PlaceboToken: empty trace(s) for {empty}")
        self.key = key or (lambda env: getattr(env, "last_seed", None))
        self.env: Any = None
        self._trace: np.ndarray | None = None
        self._tick = 0
        self._stats = {"ticks": 0}

    def bind(self, env: Any) -> PlaceboToken:
        """Replay the trace of ``env``'s episode (looked up at the first step after `reset`)."""
        self.env = env
        return self

    def reset(self, streams: Any = None) -> None:
        self._trace, self._tick = None, 0

    @property
    def ready(self) -> bool:
        return True

    @property
    def stats(self) -> dict[str, int]:
        return dict(self._stats)

    def step(self, frames: Any = None) -> float:
        """The replayed risk of this tick (``frames`` is ignored)."""
        if self._trace is None:
            if self.env is None:
                raise RuntimeError("PlaceboToken.step: no env bound; call bind(env) first")
            k = self.key(self.env)
            if k not in self.traces:
                raise KeyError(f"PlaceboToken: no donor trace for episode {k!r}")
            self._trace = self.traces[k]
        value = float(self._trace[min(self._tick, self._trace.size - 1)])
        self._tick += 1
        self._stats["ticks"] += 1
        return value
