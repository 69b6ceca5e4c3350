"""Frame windows: the one definition of which K frames a token or a snippet sees.

Numpy only. RiskToken, MIL bags and the tests all use these, so "the window RiskToken scores at
run time" and "a snippet of a bag" are the same thing by construction.
"""

from __future__ import annotations

import numpy as np

__all__ = ["causal_window", "snippet_starts", "make_snippets"]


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
