"""The scoring worker behind `RiskToken(..., asynchronous=True)`: a deadline-safe token.

The control thread keeps everything cheap and order-dependent (input checks, the ring buffers,
per-frame preprocessing, the causal windows) and hands each window to this worker, which runs the
backbone in a background thread (torch and ONNX Runtime release the GIL while they compute). A
`step` returns the newest *finished* score at once, with its age per stream: the ticks between the
arrival of the newest frame that score saw and now.

Why it stays causal by construction: a window is gathered on the control thread at the tick its
newest frame arrives, so the worker never sees a later frame. Why it stays bounded: beyond
`max_age` ticks (or before a stream's first score) `collect` either waits for the worker
(`on_stale="wait"`) or returns what it has and flags the stream stale (`on_stale="stale"`). Why a
failure is never silent: an exception in the worker (any `BaseException`) is stored and re-raised
on the control thread by every later `submit` / `collect`.

This module knows nothing of RiskToken (no import of `token`): it scores with the callable it is
given, so the sync and async paths share one scoring function.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ON_STALE", "ScoringWorker", "WorkerFailed"]

ON_STALE = ("wait", "stale")
"""What `collect` does when a stream's newest score is older than `max_age`: wait or report."""


class WorkerFailed(RuntimeError):
    """The scoring worker raised or stopped; the original exception is the `__cause__`."""


@dataclass
class _Job:
    generation: int  # full resets since construction: jobs of an older one are dropped
    windows: Any  # (M, K, *item) causal windows, a copy owned by the job
    streams: np.ndarray  # (M,) stream indices
    tick: int  # arrival tick of the windows' newest frame
    epochs: np.ndarray  # (M,) per-stream reset counts at submission


class ScoringWorker:
    """A background thread that scores submitted windows and publishes per-stream logits.

    Args:
        score: maps `(M, K, *item)` windows to float64 logits `(M,)` (raises on bad output).
        max_age: the largest age (ticks) `collect` returns without waiting or flagging.
        on_stale: "wait" (block until every stream is fresh enough) or "stale" (return at once).
    """

    def __init__(self, score: Callable[[Any], np.ndarray], max_age: int, on_stale: str) -> None:
        self._score = score
        self.max_age = max_age
        self.on_stale = on_stale
        self.superseded = 0  # jobs dropped because newer windows of all their streams were queued
        self._cond = threading.Condition()
        self._jobs: collections.deque[_Job] = collections.deque()
        self._generation = 0
        self._error: BaseException | None = None
        self._closed = False
        self.restart(0)
        self._thread = threading.Thread(target=self._run, name="vlaad-risk-token", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ control thread
    def restart(self, num_streams: int) -> None:
        """Forget every stream and every queued job (a full `RiskToken.reset`)."""
        with self._cond:
            self._generation += 1
            self._jobs.clear()
            self._logits = np.full(num_streams, np.nan)  # published, per stream
            self._seen = np.full(num_streams, -1, dtype=np.int64)  # arrival tick of newest scored
            self._queued = np.full(num_streams, -1, dtype=np.int64)  # newest submitted arrival
            self._epochs = np.zeros(num_streams, dtype=np.int64)

    def reset_streams(self, streams: np.ndarray) -> None:
        """Forget the listed streams' scores; their queued windows will not be published."""
        with self._cond:
            self._epochs[streams] += 1
            self._logits[streams] = np.nan
            self._seen[streams] = -1
            self._queued[streams] = -1

    def submit(self, windows: Any, streams: np.ndarray, tick: int) -> None:
        """Queue `windows` (a copy the caller no longer touches) of `streams`, newest frame at `tick`."""
        with self._cond:
            self._check()
            job = _Job(self._generation, windows, streams, tick, self._epochs[streams].copy())
            self._jobs.append(job)
            self._queued[streams] = tick
            self._cond.notify_all()

    def collect(self, now: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The newest published logits `(N,)`, ages `(N,)` int64 (-1: no score) and stale flags."""
        with self._cond:
            while True:
                self._check()
                age = np.where(self._seen >= 0, now - self._seen, -1)
                stale = (self._seen < 0) | (age > self.max_age)
                if self.on_stale == "stale" or not stale.any():
                    return self._logits.copy(), age, stale
                self._cond.wait(timeout=0.5)  # the timeout only re-checks that the thread lives

    def close(self) -> None:
        """Stop the thread (idempotent); queued jobs are dropped."""
        with self._cond:
            self._closed = True
            self._jobs.clear()
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check(self) -> None:
        """Raise if the token was closed or the worker failed or stopped (caller holds the lock)."""
        if self._closed:
            raise RuntimeError("this RiskToken is closed; create a new one to keep scoring")
        if self._error is not None:
            raise WorkerFailed(
                f"the RiskToken scoring worker failed: {self._error!r}"
            ) from self._error
        if not self._thread.is_alive():
            raise WorkerFailed("the RiskToken scoring worker stopped without an error")

    # ------------------------------------------------------------------ worker thread
    def _next_job(self) -> _Job | None:
        """The next job worth scoring, or None once closed (caller holds the lock)."""
        while True:
            while not self._jobs and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            job = self._jobs.popleft()
            if job.generation == self._generation:  # else: a full reset came after it
                epochs, queued = self._epochs[job.streams], self._queued[job.streams]
                if ((epochs == job.epochs) & (queued == job.tick)).any():
                    return job  # some stream's newest window: worth scoring
            self.superseded += 1

    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    job = self._next_job()
                if job is None:
                    return
                logits = self._score(job.windows)  # (M,), outside the lock: the GIL is released
                with self._cond:
                    if job.generation == self._generation:
                        live = self._epochs[job.streams] == job.epochs
                        streams = job.streams[live]
                        self._logits[streams] = logits[live]
                        self._seen[streams] = job.tick
                    self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - every failure must reach the control thread
            with self._cond:
                self._error = exc
                self._cond.notify_all()
