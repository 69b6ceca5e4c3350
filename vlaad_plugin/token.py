"""RiskToken: the streaming collision-risk token.

One call per control tick. Per stream, a ring buffer holds the last K frames, *already
preprocessed*; a frame enters every `frame_stride` ticks (20 Hz ticks, 4 Hz frames: stride 5). The
backbone runs only for streams whose buffer changed, in one batched forward; other ticks return the
cached value. Warm-up is causal: before K frames have arrived, the window is left-padded with the
earliest frame (`vlaad_plugin.windows.causal_window`). A token at tick t never depends on a frame
that arrives after t.

Arriving frames are checked against the frames the scorer was trained on (`vlaad_plugin.frames`:
on the first frames after a reset, then every 20th), with one `ForeignFramesWarning` per token
(``on_foreign``). This module imports no torch: the scorer's backend does the tensor work, so the same class runs on
ONNX Runtime with numpy only (`RiskToken.from_onnx`).
"""

from __future__ import annotations

import weakref
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ._checks import check_uint8_frames
from .frames import FrameCheck
from .rates import DEFAULT_RATES
from .token_async import ON_STALE, ScoringWorker

__all__ = ["RiskToken", "score_windows"]

TOKEN_OPTIONS = ("buffer_size", "cache", "asynchronous", "max_age", "on_stale", "on_foreign")
"""Keyword arguments of `RiskToken` itself (the rest of `from_onnx`'s go to the backend)."""


class _NumpyOps:
    """Buffer ops for raw uint8 frames (the uncached mode keeps frames unprocessed)."""

    @staticmethod
    def zeros(shape: tuple[int, ...], like: np.ndarray) -> np.ndarray:
        return np.zeros(shape, dtype=like.dtype)

    @staticmethod
    def index(array: np.ndarray) -> np.ndarray:
        return array


class RiskToken:
    """Causal, cached collision-risk token over one or many frame streams.

    Args:
        scorer: a `VLAADScorer` (any device), or a backend object (see `_torch_backend`).
        buffer_size: frames per window; must equal the backbone's `num_frames` (default).
        frame_stride: a frame enters every `frame_stride` ticks (tick 0 after a reset included).
        cache: False recomputes everything every tick (the paper's naive loop: preprocess all K
            frames and run the backbone on every tick); only for benchmarks and tests.
        asynchronous: True runs the backbone in a worker thread (`vlaad_plugin.token_async`):
            `step` returns at once with the newest finished score, `age` says how old it is.
            False (the default, for training and evaluation) scores within `step`, deterministic.
        max_age: asynchronous only: the oldest score (ticks since its newest frame arrived) that
            `step` returns as fresh; default `frame_stride`; at least `frame_stride - 1` (the age
            of a fully caught-up score just before the next frame).
        on_stale: asynchronous only: beyond `max_age`, or before a stream's first score, "wait"
            blocks until the worker catches up; "stale" returns at once (NaN before the first
            score) and flags the stream in `stale`.
        on_foreign: frames unlike the scorer's training frames (`vlaad_plugin.frames`; checked on
            the first frames after a reset, then sparsely): "warn" once per token with a
            `ForeignFramesWarning`, "error" raises ValueError, "ignore" skips the check. A scorer
            without recorded frame statistics (an old checkpoint) is not checked. The asynchronous
            mode checks pixels only (an embedding would cost a backbone call on the control thread).

    Example:
        >>> token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=0), frame_stride=5)
        >>> p = token.step(frame)          # (H, W, 3) uint8 -> float in [0, 1]
        >>> ps = token.step(frames)        # (N, H, W, 3) uint8 -> (N,) float32, one per stream
        >>> token.reset(streams=[2])       # stream 2's episode ended
        >>> with RiskToken(scorer, asynchronous=True, max_age=5) as token:  # a control loop
        ...     p = token.step(frame); age = token.age  # age (ticks) of the score p
    """

    def __init__(
        self,
        scorer: Any,
        buffer_size: int | None = None,
        frame_stride: int = DEFAULT_RATES.frame_stride,
        *,
        cache: bool = True,
        asynchronous: bool = False,
        max_age: int | None = None,
        on_stale: str = "wait",
        on_foreign: str = "warn",
    ) -> None:
        backend = scorer.token_backend() if hasattr(scorer, "token_backend") else scorer
        for name in ("num_frames", "prepare", "score", "zeros", "index"):
            if not hasattr(backend, name):
                raise TypeError(
                    f"RiskToken needs a VLAADScorer or a token backend; {type(scorer).__name__} has no {name!r}"
                )
        num_frames = int(backend.num_frames)
        if buffer_size is None:
            buffer_size = num_frames
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, int | np.integer):
            raise TypeError(f"buffer_size must be an int, got {type(buffer_size).__name__}")
        if buffer_size != num_frames:
            raise ValueError(
                f"buffer_size must equal the backbone's num_frames ({num_frames}): X-CLIP accepts "
                f"exactly that many frames per clip; got buffer_size={buffer_size}"
            )
        if (
            isinstance(frame_stride, bool)
            or not isinstance(frame_stride, int | np.integer)
            or frame_stride < 1
        ):
            raise ValueError(f"frame_stride must be an int >= 1, got {frame_stride!r}")
        self.backend = backend
        self.buffer_size = int(buffer_size)
        self.frame_stride = int(frame_stride)
        self.cache = bool(cache)
        self.asynchronous = _check_async(asynchronous, self.cache)
        self.max_age = _check_max_age(max_age, self.frame_stride)
        self.on_stale = on_stale
        if on_stale not in ON_STALE:
            raise ValueError(f"on_stale must be one of {list(ON_STALE)}, got {on_stale!r}")
        self._worker = None
        if self.asynchronous:
            # The worker holds the backend, never the token, so a dropped token stops it too.
            self._worker = ScoringWorker(partial(score_windows, backend), self.max_age, on_stale)
            weakref.finalize(self, self._worker.close)
        self._ops = backend if self.cache else _NumpyOps
        self.on_foreign = on_foreign
        self._frame_check = FrameCheck.for_backend(
            backend, on_foreign, embeddings=self.cache and not self.asynchronous
        )
        self._stats = {
            "ticks": 0,
            "stream_ticks": 0,
            "backbone_calls": 0,
            "forward_passes": 0,
            "frames_preprocessed": 0,
        }
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        buffer_size: int | None = None,
        frame_stride: int = DEFAULT_RATES.frame_stride,
        *,
        device: str = "cpu",
        cache: bool = True,
        **options: Any,
    ) -> RiskToken:
        """A token over a scorer directory (`VLAADScorer.save_pretrained`, or a `vlaad train` run)
        or a shipped scorer's name (``"highway-embedded"``, `vlaad_plugin.pretrained`);
        `options`: `asynchronous`, `max_age`, `on_stale`, `on_foreign`."""
        from .scorer import VLAADScorer

        return cls(
            VLAADScorer.from_pretrained(directory, device=device),
            buffer_size,
            frame_stride,
            cache=cache,
            **options,
        )

    @classmethod
    def from_onnx(
        cls, path: str | Path, frame_stride: int = DEFAULT_RATES.frame_stride, **kwargs: Any
    ) -> RiskToken:
        """A token over an exported ONNX scorer, run by ONNX Runtime (numpy only, no torch);
        `kwargs` are RiskToken's (`TOKEN_OPTIONS`) or the backend's (e.g. `intra_op_num_threads`)."""
        from .export.runtime import OnnxTokenBackend

        backend_kwargs = {k: kwargs.pop(k) for k in list(kwargs) if k not in TOKEN_OPTIONS}
        return cls(OnnxTokenBackend(path, **backend_kwargs), frame_stride=frame_stride, **kwargs)

    # ------------------------------------------------------------------ state
    def reset(self, streams: Any = None) -> None:
        """Forget frames. `streams=None`: everything, and the next step may change the stream count
        and frame size; otherwise only the listed streams restart (their next tick takes a frame)."""
        if streams is None:
            self._num_streams: int | None = None
            self._single = False  # started from an (H, W, 3) frame: step(None) returns a float too
            self._frame_shape: tuple[int, ...] | None = None
            self._buffer = None
            self._ticks = np.zeros(0, dtype=np.int64)  # ticks since reset, per stream
            self._filled = np.zeros(0, dtype=np.int64)  # frames received since reset
            self._slot = np.zeros(
                0, dtype=np.int64
            )  # ring position of the oldest frame / next write
            self._logits = np.zeros(0, dtype=np.float64)
            self._now = 0  # ticks since the full reset (the clock of arrival ticks and ages)
            self._arrived = np.zeros(0, dtype=np.int64)  # tick of each stream's newest frame
            self._age = np.zeros(0, dtype=np.int64)
            self._stale = np.zeros(0, dtype=bool)
            if self._worker is not None:
                self._worker.restart(0)
            if self._frame_check is not None:
                self._frame_check.restart()
            return
        idx = np.atleast_1d(np.asarray(streams))
        if idx.dtype == bool or not np.issubdtype(idx.dtype, np.integer):
            raise TypeError(f"streams must be a list of stream indices, got {streams!r}")
        if self._num_streams is None:
            return  # nothing started yet: every stream is already fresh
        if idx.size and (idx.min() < 0 or idx.max() >= self._num_streams):
            raise ValueError(
                f"streams must be indices in [0, {self._num_streams - 1}], got {idx.tolist()}"
            )
        self._ticks[idx] = 0
        self._filled[idx] = 0
        self._slot[idx] = 0
        self._logits[idx] = np.nan
        self._arrived[idx] = -1
        self._age[idx] = -1
        if self._worker is not None:
            self._worker.reset_streams(idx)

    def reset_stats(self) -> None:
        for key in self._stats:
            self._stats[key] = 0

    def close(self) -> None:
        """Stop the asynchronous worker (idempotent; nothing to stop for a synchronous token)."""
        if self._worker is not None:
            self._worker.close()

    def __enter__(self) -> RiskToken:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    @property
    def stats(self) -> dict[str, int]:
        """Counters since construction (or `reset_stats`): ticks (step calls), stream_ticks,
        backbone_calls (clips scored; asynchronous: clips handed to the worker),
        forward_passes (batched calls), frames_preprocessed."""
        return dict(self._stats)

    @property
    def frame_check(self) -> FrameCheck | None:
        """The foreign-frame check (`vlaad_plugin.frames.FrameCheck`; None: off or no statistics)."""
        return self._frame_check

    @property
    def num_streams(self) -> int | None:
        return self._num_streams

    @property
    def num_frames(self) -> int:
        return self.buffer_size

    @property
    def logit(self) -> np.ndarray:
        """Last logit per stream `(N,)` (NaN for a stream reset since its last tick)."""
        return self._logits.copy()

    @property
    def probability(self) -> np.ndarray:
        """Last collision probability per stream `(N,)` float32."""
        return _sigmoid(self._logits).astype(np.float32)

    @property
    def age(self) -> np.ndarray:
        """Per stream `(N,)` int64: ticks between the arrival of the newest frame the returned
        score saw and the last step (0 on a frame tick when caught up; -1: no score yet)."""
        return self._age.copy()

    @property
    def stale(self) -> np.ndarray:
        """Per stream: the last returned score is older than `max_age` or missing (only with
        `asynchronous=True, on_stale="stale"`; otherwise all False)."""
        return self._stale.copy()

    @property
    def ready(self) -> np.ndarray:
        """Per stream: True once K real frames filled the window (before that: warm-up padding)."""
        return self._filled >= self.buffer_size

    @property
    def needs_frame(self) -> np.ndarray:
        """Per stream: whether the next `step` consumes that stream's frame. When none does,
        `step(None)` is allowed, so a caller may skip rendering on those ticks."""
        return self._ticks % self.frame_stride == 0

    def as_tensor(self, device: Any = None):
        """Last probabilities as a torch tensor `(N, 1)` float32 (for policies)."""
        import torch

        return torch.from_numpy(self.probability.reshape(-1, 1)).to(device or "cpu")

    # ------------------------------------------------------------------ the tick
    def step(self, frames: Any = None) -> float | np.ndarray:
        """Advance every stream by one tick.

        Args:
            frames: `(H, W, 3)` uint8 for one stream, `(N, H, W, 3)` uint8 for N streams (numpy or
                torch). May be None on ticks where no stream needs a frame (`needs_frame`).

        Returns:
            The collision probability: a float for an `(H, W, 3)` input (or None after one), else
            `(N,)` float32.
        """
        single = self._single
        if frames is None:
            if self._num_streams is None:
                raise ValueError("the first step after reset() needs frames: got None")
            waiting = np.flatnonzero(self.needs_frame)
            if waiting.size:
                raise ValueError(
                    f"streams {waiting.tolist()} take a frame at this tick; frames=None is only "
                    "allowed when no stream needs one (see needs_frame)"
                )
        else:
            check_uint8_frames(frames, (3, 4), "frames", "(H, W, 3) or (N, H, W, 3)")
            if hasattr(frames, "detach"):
                frames = frames.detach().cpu().numpy()
            single = frames.ndim == 3
            if single:
                frames = frames[None]
            self._check_streams(frames, single)
        if self._worker is not None and self._worker.closed:
            raise RuntimeError("this RiskToken is closed; create a new one to keep scoring")
        arriving = np.flatnonzero(self.needs_frame)
        if self._frame_check is not None and arriving.size:
            self._frame_check.observe(frames, arriving, self._full_windows)  # O(1) unless due
        if arriving.size:
            self._push(frames, arriving)
            self._arrived[arriving] = self._now
        dirty = arriving if self.cache else np.arange(self._num_streams)
        if self._worker is not None:
            if dirty.size:
                self._worker.submit(self._windows(dirty), dirty, self._now)
                self._count_scored(len(dirty))
            self._logits, self._age, self._stale = self._worker.collect(self._now)
        else:
            if dirty.size:
                self._score(dirty)
            self._age = np.where(self._arrived >= 0, self._now - self._arrived, -1)
        self._ticks += 1
        self._now += 1
        self._stats["ticks"] += 1
        self._stats["stream_ticks"] += self._num_streams
        probs = _sigmoid(self._logits).astype(np.float32)
        return float(probs[0]) if single else probs

    def _check_streams(self, frames: np.ndarray, single: bool) -> None:
        count, shape = len(frames), tuple(frames.shape[1:])
        if count < 1:
            raise ValueError("frames must hold at least one stream, got shape (0, ...)")
        if self._num_streams is None:
            check = getattr(self.backend, "check_frames", None)  # e.g. an ONNX graph's fixed size
            if check is not None:
                check(frames)  # before anything is stored, so a bad first step leaves no state
            self._num_streams, self._frame_shape, self._single = count, shape, single
            self._ticks = np.zeros(count, dtype=np.int64)
            self._filled = np.zeros(count, dtype=np.int64)
            self._slot = np.zeros(count, dtype=np.int64)
            self._logits = np.full(count, np.nan)
            self._arrived = np.full(count, -1, dtype=np.int64)
            self._age = np.full(count, -1, dtype=np.int64)
            self._stale = np.zeros(count, dtype=bool)
            if self._worker is not None:
                self._worker.restart(count)
            return
        if count != self._num_streams:
            raise ValueError(
                f"got frames for {count} streams, but this token has {self._num_streams}; "
                "call reset() to change the number of streams"
            )
        if shape != self._frame_shape:
            raise ValueError(
                f"frame size changed mid-stream: expected {self._frame_shape}, got {shape}; "
                "call reset() before switching resolution"
            )

    def _push(self, frames: np.ndarray, arriving: np.ndarray) -> None:
        """Write the arriving streams' new frames into their ring buffers (preprocessed once)."""
        ops, size = self._ops, self.buffer_size
        if self.cache:
            items = self.backend.prepare(frames[arriving])  # (M, *item)
            self._stats["frames_preprocessed"] += len(arriving)
        else:
            items = np.array(frames[arriving], copy=True)  # (M, H, W, 3) raw
        if self._buffer is None:
            self._buffer = ops.zeros((self._num_streams, size, *items.shape[1:]), like=items)
        starting = self._filled[arriving] == 0
        if starting.any():  # warm-up: the earliest frame fills the whole window
            pos = np.flatnonzero(starting)
            self._buffer[ops.index(arriving[pos])] = items[ops.index(pos)][:, None]
        self._buffer[ops.index(arriving), ops.index(self._slot[arriving])] = items
        self._slot[arriving] = (self._slot[arriving] + 1) % size
        self._filled[arriving] += 1

    def _windows(self, dirty: np.ndarray) -> Any:
        """The causal windows of the `dirty` streams, a copy `(M, K, *item)`, oldest frame first."""
        ops, size = self._ops, self.buffer_size
        order = (
            self._slot[dirty][:, None] + np.arange(size)[None, :]
        ) % size  # (M, K), oldest first
        return self._buffer[ops.index(dirty[:, None]), ops.index(order)]  # (M, K, *item)

    def _full_windows(self, count: int) -> Any:
        """Up to `count` buffered windows of streams whose window holds K real frames, or None."""
        full = np.flatnonzero(self.ready)[:count]
        return self._windows(full) if full.size and self._buffer is not None else None

    def _count_scored(self, clips: int) -> None:
        self._stats["backbone_calls"] += clips
        self._stats["forward_passes"] += 1

    def _score(self, dirty: np.ndarray) -> None:
        size = self.buffer_size
        windows = self._windows(dirty)  # (M, K, *item)
        if not self.cache:
            flat = windows.reshape(-1, *windows.shape[2:])  # (M*K, H, W, 3)
            prepared = self.backend.prepare(flat)
            windows = prepared.reshape(len(dirty), size, *prepared.shape[1:])
            self._stats["frames_preprocessed"] += len(flat)
        self._logits[dirty] = score_windows(self.backend, windows)
        self._count_scored(len(dirty))


def score_windows(backend: Any, windows: Any) -> np.ndarray:
    """A token backend's float64 logits `(M,)` for windows `(M, K, *item)`, checked.

    Shared by the synchronous path and the asynchronous worker (which raises the same errors).
    """
    logits = np.asarray(backend.score(windows), dtype=np.float64).reshape(-1)
    if logits.shape != (len(windows),):
        raise RuntimeError(f"backend returned {logits.shape} logits for {len(windows)} windows")
    if not np.isfinite(logits).all():
        raise ValueError("the scorer produced a non-finite logit; its weights may be corrupt")
    return logits


def _check_async(asynchronous: Any, cache: bool) -> bool:
    if not isinstance(asynchronous, bool):
        raise TypeError(f"asynchronous must be a bool, got {asynchronous!r}")
    if asynchronous and not cache:
        raise ValueError(
            "asynchronous=True needs cache=True (the uncached loop is only for benchmarks)"
        )
    return asynchronous


def _check_max_age(max_age: Any, frame_stride: int) -> int:
    if max_age is None:
        return frame_stride
    if isinstance(max_age, bool) or not isinstance(max_age, int | np.integer):
        raise TypeError(f"max_age must be an int (ticks), got {max_age!r}")
    if max_age < frame_stride - 1:
        raise ValueError(
            f"max_age must be >= frame_stride - 1 = {frame_stride - 1} (a caught-up score is that "
            f"old just before the next frame, so a smaller bound could never be met); got {max_age}"
        )
    return int(max_age)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))
