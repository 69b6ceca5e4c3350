"""Cutting fixed-length clips out of an episode's frame stream (pure functions, no simulator).

A collision clip of ``L`` frames places the collision frame at position ``p`` (0-based index inside
the clip), so it spans episode frames ``[c - p, c - p + L)``. The base cut draws ``p`` uniformly
from the frames between 2.5 s and 7.5 s (the paper's rule: frames 10..30 at 4 Hz); each of the
augmented re-cuts draws ``p`` uniformly from ``[0.1 L, 0.9 L]``. Near the start or end of an episode
only the positions that keep the whole clip inside the episode are drawn from; when none is left
the cut is dropped (and counted) rather than padded, so no clip contains invented frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Cut", "position_range", "feasible_range", "collision_cuts", "normal_windows"]


@dataclass(frozen=True)
class Cut:
    """One clip cut from an episode.

    Attributes:
        start: first episode frame of the clip.
        position: collision frame index inside the clip (None for normal clips).
        augmented: True for the re-cuts of the x5 augmentation.
        index: 0 for the base cut, 1..n for the augmented ones (normal: window number).
    """

    start: int
    position: int | None
    augmented: bool
    index: int


def position_range(
    clip_frames: int, lo: float, hi: float, *, in_seconds: bool, fps: float
) -> tuple[int, int]:
    """Integer collision positions allowed by a rule, inclusive.

    Args:
        clip_frames: clip length L.
        lo, hi: bounds in seconds (``in_seconds``) or as fractions of L.
        fps: frame rate (for seconds).
    """
    if in_seconds:
        a, b = math.ceil(lo * fps - 1e-9), math.floor(hi * fps + 1e-9)
    else:
        a, b = math.ceil(lo * clip_frames - 1e-9), math.floor(hi * clip_frames + 1e-9)
    a, b = max(0, a), min(clip_frames - 1, b)
    if a > b:
        raise ValueError(
            f"empty collision-position range [{lo}, {hi}] for a {clip_frames}-frame clip"
        )
    return a, b


def feasible_range(
    collision_frame: int, episode_frames: int, clip_frames: int, lo: int, hi: int
) -> tuple[int, int] | None:
    """Positions in [lo, hi] that keep the clip inside the episode, or None.

    The clip starts at ``collision_frame - p`` (>= 0) and ends at ``start + clip_frames``
    (<= ``episode_frames``).
    """
    a = max(lo, collision_frame + clip_frames - episode_frames)
    b = min(hi, collision_frame)
    return (a, b) if a <= b else None


def collision_cuts(
    collision_frame: int,
    episode_frames: int,
    *,
    clip_frames: int,
    base_range: tuple[int, int],
    aug_range: tuple[int, int],
    augment: int,
    rng: np.random.Generator,
) -> tuple[list[Cut], int]:
    """The base cut and ``augment`` re-cuts of one collision.

    Returns:
        (cuts, dropped): the feasible cuts and how many were dropped at episode boundaries.
    """
    if not 0 <= collision_frame < episode_frames:
        raise ValueError(
            f"collision_frame: expected in [0, {episode_frames - 1}], got {collision_frame}"
        )
    cuts: list[Cut] = []
    dropped = 0
    for k in range(augment + 1):
        lo, hi = base_range if k == 0 else aug_range
        rng_k = feasible_range(collision_frame, episode_frames, clip_frames, lo, hi)
        if rng_k is None:
            dropped += 1
            continue
        p = int(rng.integers(rng_k[0], rng_k[1] + 1))
        cuts.append(Cut(start=collision_frame - p, position=p, augmented=k > 0, index=k))
    return cuts, dropped


def normal_windows(usable_frames: int, *, clip_frames: int, stride: int, limit: int) -> list[Cut]:
    """Windows of ``clip_frames`` every ``stride`` frames in ``[0, usable_frames)``, at most ``limit``."""
    if stride < 1:
        raise ValueError(f"stride: expected >= 1 frame, got {stride}")
    out = []
    start = 0
    while start + clip_frames <= usable_frames and len(out) < limit:
        out.append(Cut(start=start, position=None, augmented=False, index=len(out)))
        start += stride
    return out
