"""Frame windows: the one definition of which K frames a token or a snippet sees.

Numpy only. RiskToken, MIL bags and the tests all use these, so "the window RiskToken scores at
run time" and "a snippet of a bag" are the same thing by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "MAX_RISK_HISTORY",
    "TickHistory",
    "causal_window",
    "check_history_length",
    "make_snippets",
    "history_index",
    "snippet_starts",
]

MAX_RISK_HISTORY = 64
"""The longest history (risks, frames) a policy may read (`TickHistory`)."""


def causal_window(frames: np.ndarray, num_frames: int) -> np.ndarray:
    """The last `num_frames` of `frames` (oldest first), left-padded with the earliest frame.

    This is RiskToken's warm-up rule: with n < K frames seen, the window is
    `[f0] * (K - n) + [f0, ..., f(n-1)]`; it never uses a frame from the future.

    Args:
        frames: `(n, ...)` with n >= 1, oldest first.
        num_frames: K.

    Returns:
        `(K, ...)` array.
    """
    n = len(frames)
    if n < 1:
        raise ValueError("causal_window needs at least one frame")
    idx = np.arange(n - num_frames, n).clip(min=0)  # (K,)
    return frames[idx]


def snippet_starts(length: int, num_frames: int, stride: int) -> np.ndarray:
    """Start indices of the full K-frame windows of a clip of `length` frames.

    Windows start at 0, stride, 2·stride, ...; when the clip's end is not reached exactly, one more
    window ending on the last frame is added, so every frame belongs to some snippet.
    """
    if stride < 1:
        raise ValueError(f"snippet stride must be >= 1, got {stride}")
    if length < num_frames:
        raise ValueError(
            f"a clip of {length} frames is shorter than one snippet of {num_frames} frames"
        )
    starts = list(range(0, length - num_frames + 1, stride))
    if starts[-1] != length - num_frames:
        starts.append(length - num_frames)
    return np.asarray(starts, dtype=np.int64)


def make_snippets(frames: np.ndarray, num_frames: int, stride: int) -> np.ndarray:
    """A clip `(L, H, W, 3)` → its bag of snippets `(T, K, H, W, 3)` (a copy)."""
    starts = snippet_starts(len(frames), num_frames, stride)
    idx = starts[:, None] + np.arange(num_frames)[None, :]  # (T, K)
    return frames[idx]


# ---- histories of a policy input (issue 15's levers) ------------------------------------------
def check_history_length(value: Any, name: str) -> int:
    """``value`` if it is an int in [1, `MAX_RISK_HISTORY`], else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_RISK_HISTORY:
        raise ValueError(f"{name} must be an int in [1, {MAX_RISK_HISTORY}], got {value!r}")
    return value


class TickHistory:
    """The last ``length`` values of one stream, ``stride`` ticks apart, oldest first.

    ``push(value)`` once per tick (a risk, a frame: any array-like of a fixed shape) returns
    ``(length, *value.shape)``: the values of ticks ``t - (length - 1) * stride, ..., t - stride,
    t``, where a tick before the stream's start reads the first value (`causal_window`'s warm-up
    rule). Only pushed values are read, so the history is causal. With ``stride`` = the ticks
    between two rows stored at the frame rate, an agent pushing every tick gets, on each such
    tick, the history `history_index` gives that row.
    """

    def __init__(self, length: int, stride: int = 1) -> None:
        self.length = check_history_length(length, "length")
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an int >= 1, got {stride!r}")
        self.stride = stride
        self._ticks: list[np.ndarray] = []

    def reset(self) -> None:
        self._ticks = []

    def push(self, value: Any) -> np.ndarray:
        value = np.array(value)  # a copy: a renderer may reuse its frame buffer
        span = (self.length - 1) * self.stride + 1  # the ticks a history reaches back over
        if not self._ticks:
            self._ticks = [value] * span
        else:
            if value.shape != self._ticks[-1].shape:
                raise ValueError(
                    f"TickHistory: values must keep one shape, got {value.shape} after "
                    f"{self._ticks[-1].shape} (reset() between streams)"
                )
            self._ticks.append(value)
            del self._ticks[:-span]
        return np.stack(self._ticks[:: self.stride])  # (length, *value.shape)


def history_index(streams: Sequence[np.ndarray], length: int) -> np.ndarray:
    """Row indices of several streams, each in time order (as `DrivingDataset.episodes` gives
    them), -> ``(N, length)`` row indices: each row's last ``length`` rows of its own stream,
    oldest first, the stream's first row repeated before its start (`causal_window`). Row t's
    history reads no later row of its stream and no row of another. The streams must cover
    rows ``0 .. N-1`` once each."""
    check_history_length(length, "length")
    streams = [np.asarray(rows, dtype=np.int64).reshape(-1) for rows in streams]
    n = sum(len(rows) for rows in streams)
    if n and not np.array_equal(np.sort(np.concatenate(streams)), np.arange(n)):
        raise ValueError(f"history_index: the streams must cover rows 0 .. {n - 1} once each")
    out = np.empty((n, length), dtype=np.int64)
    for rows in streams:
        for t in range(len(rows)):
            out[rows[t]] = causal_window(rows[: t + 1], length)
    return out
