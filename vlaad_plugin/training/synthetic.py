"""A synthetic clip dataset in the manifest format, for tests, smoke runs and benchmarks.

Each clip is a noisy grey road with a white "ego" block moving right. In a collision clip a red
block approaches the ego over the ``approach`` frames before ``collision_frame`` and the scene
flashes red for ``flash`` frames at impact, then calms down again; normal clips have a harmless
block far away. So the collision class is learnable from the frames, and the evidence is
localised in time (the MIL peak should sit at the collision).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vlaad_plugin.data import ClipRecord, ManifestWriter, write_frames
from vlaad_plugin.rates import DEFAULT_RATES

__all__ = ["synthetic_frames", "write_synthetic_manifest"]


def synthetic_frames(
    collision: bool,
    rng: np.random.Generator,
    length: int = 24,
    size: int = 64,
    approach: int = 4,
    flash: int = 3,
) -> tuple[np.ndarray, int | None]:
    """One clip ``(length, size, size, 3)`` uint8 and its collision frame (None when normal)."""
    frames = np.full((length, size, size, 3), 70, np.uint8)
    frames += rng.integers(0, 25, frames.shape, dtype=np.uint8)
    lo = min(approach + 2, length - 1)
    cf = int(rng.integers(lo, max(lo + 1, length - flash))) if collision else None
    block = max(4, size // 6)
    lane = size // 2
    offset = int(rng.integers(0, size))
    for t in range(length):
        x = (offset + 2 * t) % (size - block)
        frames[t, lane : lane + block, x : x + block] = 235  # ego
        if collision and cf is not None and cf - approach <= t < cf + flash:
            gap = max(0, cf - t) * (size // (2 * approach + 2))
            oy = max(0, lane - block - gap)
            frames[t, oy : oy + block, x : x + block, 0] = 240  # red block closing in
            frames[t, oy : oy + block, x : x + block, 1:] = 30
        if collision and cf is not None and cf <= t < cf + flash:
            frames[t, :, :, 0] = np.maximum(frames[t, :, :, 0], 200)  # impact flash
        if not collision:
            frames[t, 2 : 2 + block, (x + size // 2) % (size - block) :][:, :block] = 150
    return frames, cf


def write_synthetic_manifest(
    root: str | os.PathLike,
    n_collision: int = 12,
    n_normal: int = 12,
    *,
    length: int = 24,
    size: int = 64,
    seed: int = 0,
    splits: tuple[str, ...] = ("train", "train", "train", "val", "test"),
    suffix: str = ".avi",
) -> Path:
    """Write clips (OpenCV, lossless AVI by default) and ``root/manifest.jsonl``; return its path."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    kinds = [True] * n_collision + [False] * n_normal
    order = rng.permutation(len(kinds))
    counters = {True: 0, False: 0}
    path = root / "manifest.jsonl"
    with ManifestWriter(path, resume=False, fsync=False) as writer:
        for n, j in enumerate(order):
            collision = kinds[j]
            k = counters[collision]
            counters[collision] += 1
            frames, cf = synthetic_frames(collision, rng, length, size)
            cid = f"{'col' if collision else 'nor'}{k:04d}"
            rel = f"clips/{cid}{suffix}"
            write_frames(frames, root / rel, fps=DEFAULT_RATES.frame_hz, fsync=False)
            caption = (
                "a red car closes in and collides with the ego vehicle"
                if collision
                else f"the ego vehicle drives normally in lane {n % 3}"
            )
            writer.append(
                ClipRecord(
                    clip_id=cid,
                    frames=rel,
                    label="collision" if collision else "normal",
                    caption=caption,
                    split=splits[k % len(splits)],
                    collision_frame=cf,
                    num_frames=length,
                    fps=DEFAULT_RATES.frame_hz,
                    source="synthetic",
                    seed=seed,
                )
            )
    return path
