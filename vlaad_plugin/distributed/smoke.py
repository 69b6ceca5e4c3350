"""Fault injection and a tiny synthetic shard, for testing and benchmarking the scale-out paths.

`KillOnce` wraps any shard function (e.g. the real ``collect_shard``) so that the worker process
running one chosen shard is SIGKILLed mid-shard on its first attempt only (a marker file records
the attempt, so Ray's retry runs normally). `synthetic_shard` is a dependency-light stand-in for a
collection shard: deterministic frames from (scenario, seed), written atomically, records returned.
"""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin.data import ClipRecord, write_frames
from vlaad_plugin.rates import DEFAULT_RATES

__all__ = ["KillOnce", "synthetic_shard", "busy_shard", "warm_worker", "hashed_caption_embeddings"]


class KillOnce:
    """Call ``fn(shard)``; for ``target`` on its first attempt, SIGKILL this process mid-call.

    Args:
        fn: the shard function (picklable).
        target: the shard whose first attempt dies (None: whichever shard starts first).
        marker: a file path; created on the fatal attempt, so later attempts run normally.
        after_s: seconds into the call at which the process is killed (from a timer thread, so it
            dies while ``fn`` is running); 0 kills before ``fn`` starts.
    """

    def __init__(
        self, fn, target: Any = None, *, marker: str | os.PathLike, after_s: float = 0.5
    ) -> None:
        if not callable(fn):
            raise TypeError(f"fn: expected a callable, got {type(fn).__name__}")
        if not isinstance(after_s, int | float) or after_s < 0:
            raise ValueError(f"after_s: expected a number >= 0, got {after_s!r}")
        self.fn, self.target, self.marker, self.after_s = fn, target, str(marker), float(after_s)

    def __call__(self, shard: Any) -> Any:
        if self.target is None or shard == self.target:
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                fd = None  # a retry: run normally
            if fd is not None:
                os.write(fd, f"{os.getpid()}\n".encode())
                os.fsync(fd)
                os.close(fd)
                if self.after_s == 0:
                    os.kill(os.getpid(), signal.SIGKILL)
                timer = threading.Timer(self.after_s, os.kill, (os.getpid(), signal.SIGKILL))
                timer.daemon = True
                timer.start()
                result = self.fn(shard)
                time.sleep(3600)  # fn was faster than the timer: die before returning anyway
                return result  # pragma: no cover
        return self.fn(shard)


def _shard_seed(scenario: str, seed: int) -> int:
    return int.from_bytes(hashlib.sha256(f"{scenario}/{seed}".encode()).digest()[:8], "little")


def synthetic_shard(
    shard: tuple[str, int],
    *,
    out_dir: str | os.PathLike,
    clips: int = 2,
    frames: int = 8,
    size: int = 16,
    seconds_per_clip: float = 0.0,
) -> list:
    """A deterministic stand-in for a collection shard: ``clips`` random clips of ``(scenario, seed)``.

    Frames go through `vlaad_plugin.data.write_frames` (atomic, lossless) under
    ``out_dir/clips/``; the returned `ClipRecord`s alternate collision / normal.
    ``seconds_per_clip`` adds simulated work (a sleep) per clip, for overlap measurements.
    """
    scenario, seed = shard
    rng = np.random.default_rng(_shard_seed(scenario, seed))
    out = Path(out_dir)
    records = []
    for c in range(clips):
        clip_id = f"{scenario}_s{seed}_c{c}"
        video = rng.integers(0, 256, size=(frames, size, size, 3), dtype=np.uint8)  # (L, H, W, 3)
        rel = f"clips/{clip_id}.avi"
        write_frames(video, out / rel)
        if seconds_per_clip:
            time.sleep(seconds_per_clip)
        collision = c % 2 == 0
        cf = int(rng.integers(0, frames)) if collision else None
        records.append(
            ClipRecord(
                clip_id=clip_id,
                frames=rel,
                label="collision" if collision else "normal",
                caption=f"a {'collision' if collision else 'normal drive'} in {scenario}",
                split="train",
                collision_frame=cf,
                num_frames=frames,
                fps=DEFAULT_RATES.frame_hz,
                source="synthetic",
                scenario=scenario,
                seed=int(seed),
                infraction=(
                    {"type": "vehicle", "frame": cf, "message": "synthetic", "scenario": scenario}
                    if collision
                    else None
                ),
            )
        )
    return records


def busy_shard(shard: tuple[str, int], *, iterations: int = 2000) -> dict:
    """CPU-bound stand-in for a rollout (a fixed amount of numpy work), for speed-up benchmarks."""
    rng = np.random.default_rng(_shard_seed(*shard))
    a = rng.standard_normal((64, 64))  # (64, 64)
    b = rng.standard_normal((64, 64)) / 4.0  # keeps tanh(a @ b) away from 0 and from saturation
    for _ in range(iterations):
        a = np.tanh(a @ b)
    return {"shard": list(shard), "iterations": iterations, "checksum": float(a.sum())}


def warm_worker(modules: tuple[str, ...], seconds: float = 1.0) -> int:
    """Import ``modules`` in this worker, then hold it for ``seconds`` (so N such tasks occupy N
    distinct workers): benchmarks exclude each worker's one-time imports this way."""
    import importlib

    for name in modules:
        importlib.import_module(name)
    time.sleep(seconds)
    return os.getpid()


def hashed_caption_embeddings(texts: list[str], dim: int = 384):
    """Deterministic stand-in caption embeddings ``(N, dim)`` (MiniLM's width by default).

    For tests and benchmarks that exercise training without loading a text model: pre-fill the
    caption cache with these under the real encoder's id.
    """
    import torch

    rows = []
    for t in texts:
        seed = int.from_bytes(hashlib.sha256(t.encode()).digest()[:8], "little")
        rows.append(np.random.default_rng(seed).standard_normal(dim).astype(np.float32))
    return torch.from_numpy(np.stack(rows)) if rows else torch.zeros(0, dim)  # (N, dim)
