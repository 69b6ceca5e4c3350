"""Executors: where independent shards run (in-process, a local process pool, or Ray tasks).

Every executor is a callable ``executor(fn, items)`` returning an iterator of ``fn(item)``
results **in the order of items**, so the caller writes its manifest / records exactly as a single
process would. Collection (`vlaad_plugin.collect`) and closed-loop evaluation
(`vlaad_plugin.closedloop`) both take one::

    collect(PRESETS["quick"], "runs/quick", executor=LocalExecutor(4))
    with RayExecutor(address="auto", max_retries=3) as ex:        # address=None: a local Ray
        collect(PRESETS["quick"], "runs/quick", executor=ex)
        rows = evaluate(agents, routes, seeds, executor=ex)
        futures = [ex.submit(fn, shard) for shard in shards]      # or as a concurrent.futures pool

`RayExecutor` runs one Ray task per shard; a worker lost mid-shard loses only that unfinished shard
and Ray re-runs it (``max_retries``). Ray is an optional extra (``pip install 'vlaad-plugin[ray]'``)
imported lazily when a `RayExecutor` is built. Task functions and their arguments travel through
Ray's in-memory serialisation (cloudpickle): the transport between our own processes, never a file
loaded from disk.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import math
import multiprocessing as mp
import os
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

__all__ = [
    "EXECUTOR_KINDS",
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "SerialExecutor",
    "add_executor_arguments",
    "executor_from_args",
]

EXECUTOR_KINDS = ("process", "ray")

Executor = Callable[[Callable, Iterable], Iterator]
"""``executor(fn, items)`` -> iterator of ``fn(item)`` results **in the order of items**."""


class SerialExecutor:
    """Runs items one after another in this process."""

    def __call__(self, fn, items):
        for item in items:
            yield fn(item)


class LocalExecutor:
    """A local process pool (forked workers on Linux, spawned elsewhere; ordered results).

    Args:
        workers: number of worker processes (1 runs in-process).
    """

    def __init__(self, workers: int = 1) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
        self.workers = workers

    def __call__(self, fn, items):
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            yield from SerialExecutor()(fn, items)
            return
        # fork on Linux: workers start in milliseconds instead of re-importing the stack for
        # seconds; the parent never initialises pygame's display (only workers render).
        method = "fork" if sys.platform.startswith("linux") else "spawn"
        ctx = mp.get_context(method)
        with ctx.Pool(self.workers, initializer=_worker_init) as pool:
            yield from pool.imap(fn, items, chunksize=1)


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    if sys.platform.startswith("linux"):  # die with the parent (kill -9 of `vlaad collect`)
        try:
            import ctypes
            import signal

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:
            pass


def _import_ray():
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the Ray executor needs Ray: pip install 'vlaad-plugin[ray]' (or use --executor process)"
        ) from exc
    return ray


def _call(fn: Callable, args: tuple, kwargs: dict) -> Any:
    """The body of every Ray task: one shard."""
    return fn(*args, **kwargs)


def _check_address(address: Any) -> str | None:
    if address is None or address == "local":
        return None
    if not isinstance(address, str) or not address.strip():
        raise ValueError(
            "ray address: expected None/'local' (start a local Ray), 'auto' (the running cluster), "
            f"'HOST:PORT' or 'ray://HOST:PORT', got {address!r}"
        )
    if address != "auto" and not address.startswith("ray://"):
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ValueError(
                f"ray address: expected 'auto', 'HOST:PORT' or 'ray://HOST:PORT', got {address!r} "
                "(missing the port? the head node listens on 6379 by default)"
            )
    return address


class RayExecutor(cf.Executor):
    """A `concurrent.futures.Executor` whose tasks are Ray tasks (drop-in for a process pool).

    Args:
        address: None or ``"local"`` starts a single-node Ray on this machine (no dashboard);
            ``"auto"`` joins the cluster this machine belongs to (``ray start``);
            ``"HOST:PORT"`` / ``"ray://HOST:PORT"`` joins that head node. Ignored (the running
            instance is used) when Ray is already initialised in this process.
        max_workers: at most this many tasks in flight (None: as many as the cluster's CPUs allow).
        max_retries: re-runs of a task whose worker process died (system failures).
        retry_exceptions: also re-run a task that raised (off: a shard's bug fails fast).
        num_cpus_per_task: CPUs Ray reserves per task.
        num_cpus: CPUs of the local Ray started when ``address`` is None (None: all).
        init_kwargs: extra `ray.init` keywords (e.g. ``runtime_env`` for a cluster).
    """

    def __init__(
        self,
        address: str | None = None,
        *,
        max_workers: int | None = None,
        max_retries: int = 3,
        retry_exceptions: bool = False,
        num_cpus_per_task: float = 1.0,
        num_cpus: int | None = None,
        init_kwargs: dict[str, Any] | None = None,
    ) -> None:
        address = _check_address(address)
        if max_workers is not None and (
            isinstance(max_workers, bool) or not isinstance(max_workers, int) or max_workers < 1
        ):
            raise ValueError(f"max_workers: expected None or an int >= 1, got {max_workers!r}")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries: expected an int >= 0, got {max_retries!r}")
        if not isinstance(retry_exceptions, bool):
            raise TypeError(f"retry_exceptions: expected a bool, got {retry_exceptions!r}")
        ok = isinstance(num_cpus_per_task, int | float) and not isinstance(num_cpus_per_task, bool)
        if not ok or not math.isfinite(num_cpus_per_task) or num_cpus_per_task <= 0:
            raise ValueError(f"num_cpus_per_task: expected a number > 0, got {num_cpus_per_task!r}")
        if num_cpus is not None and (
            isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1
        ):
            raise ValueError(f"num_cpus: expected None or an int >= 1, got {num_cpus!r}")
        if init_kwargs is not None and not isinstance(init_kwargs, dict):
            raise TypeError(f"init_kwargs: expected a dict, got {type(init_kwargs).__name__}")
        ray = _import_ray()
        self._ray = ray
        self._owns_ray = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"log_to_driver": False, **(init_kwargs or {})}
            if address is None:
                kwargs.setdefault("include_dashboard", False)
                ray.init(num_cpus=num_cpus, **kwargs)
            else:
                ray.init(address=address, **kwargs)
            self._owns_ray = True
        self.max_workers = max_workers
        self.max_retries = max_retries
        self._remote = ray.remote(
            num_cpus=num_cpus_per_task, max_retries=max_retries, retry_exceptions=retry_exceptions
        )(_call)
        self._lock = threading.Lock()
        self._pending: deque = deque()
        self._inflight = 0
        self._shutdown = False
        self.stats = {"submitted": 0, "completed": 0, "failed": 0}

    # concurrent.futures.Executor API ------------------------------------------------------------

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> cf.Future:
        """Schedule ``fn(*args, **kwargs)`` as one Ray task; returns a `concurrent.futures.Future`."""
        if not callable(fn):
            raise TypeError(f"submit: expected a callable, got {type(fn).__name__}")
        outer: cf.Future = cf.Future()
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot schedule new futures after shutdown")
            self._pending.append((outer, fn, args, kwargs))
            self.stats["submitted"] += 1
        self._pump()
        return outer

    def __call__(self, fn: Callable, items: Iterable[Any]):
        """``executor(fn, items)``: an iterator of ``fn(item)`` results in the order of ``items``.

        The `Executor` calling convention (collection and closed-loop evaluation): all items are scheduled at once (at most
        ``max_workers`` in flight) and results are yielded in order, so the caller writes its
        manifest / records exactly as a single process would.
        """
        futures = [self.submit(fn, item) for item in items]
        try:
            for fut in futures:
                yield fut.result()
        finally:
            for fut in futures:  # the caller stopped early: drop what has not started
                fut.cancel()

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Stop accepting tasks; with ``wait`` block until in-flight ones end; stop an owned Ray."""
        with self._lock:
            self._shutdown = True
            dropped = list(self._pending) if cancel_futures else []
            if cancel_futures:
                self._pending.clear()
        for outer, *_ in dropped:
            outer.cancel()
        if wait:
            while True:
                with self._lock:
                    busy = self._inflight + len(self._pending)
                if not busy:
                    break
                threading.Event().wait(0.02)
        if self._owns_ray and wait:
            self._ray.shutdown()
            self._owns_ray = False

    # internals -----------------------------------------------------------------------------------

    def _pump(self) -> None:
        while True:
            with self._lock:
                if not self._pending or (
                    self.max_workers is not None and self._inflight >= self.max_workers
                ):
                    return
                outer, fn, args, kwargs = self._pending.popleft()
                self._inflight += 1
            if not outer.set_running_or_notify_cancel():
                with self._lock:
                    self._inflight -= 1
                continue
            try:
                inner = self._remote.remote(fn, args, kwargs).future()
            except BaseException as exc:  # e.g. an argument Ray cannot serialise
                with self._lock:
                    self._inflight -= 1
                    self.stats["failed"] += 1
                outer.set_exception(exc)
                continue
            inner.add_done_callback(functools.partial(self._done, outer))

    def _done(self, outer: cf.Future, inner: cf.Future) -> None:
        exc = inner.exception()
        with self._lock:
            self._inflight -= 1
            self.stats["failed" if exc is not None else "completed"] += 1
        if exc is not None:
            # A task's own exception arrives wrapped in RayTaskError: re-raise it as its own class.
            cause = getattr(exc, "as_instanceof_cause", None)
            outer.set_exception(cause() if callable(cause) else exc)
        else:
            outer.set_result(inner.result())
        self._pump()


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--executor``, ``--ray-address`` and ``--max-retries`` to a subcommand's parser."""
    group = parser.add_argument_group("scale-out (see docs: running on a cluster)")
    group.add_argument(
        "--executor",
        choices=EXECUTOR_KINDS,
        default="process",
        help="where shards run: local worker processes (default) or Ray tasks",
    )
    group.add_argument(
        "--ray-address",
        default=None,
        metavar="auto|HOST:PORT",
        help="join this Ray cluster (implies --executor ray); without it --executor ray starts a "
        "local single-node Ray",
    )
    group.add_argument(
        "--max-retries",
        type=int,
        default=3,
        help="Ray: re-runs of a shard whose worker died (default 3)",
    )


def executor_from_args(
    args: argparse.Namespace, *, workers: int | None = None
) -> RayExecutor | None:
    """The executor the flags of `add_executor_arguments` ask for.

    Returns:
        A `RayExecutor` for ``--executor ray`` or ``--ray-address`` (``workers`` bounds the tasks
        in flight; None lets the cluster's CPUs decide), else None: the caller's local default
        (e.g. ``collect(..., executor=None, workers=N)`` uses its process pool).
    """
    kind = getattr(args, "executor", "process")
    if kind not in EXECUTOR_KINDS:
        raise ValueError(f"--executor: expected one of {EXECUTOR_KINDS}, got {kind!r}")
    address = getattr(args, "ray_address", None)
    if kind == "process" and address is None:
        return None
    return RayExecutor(address, max_workers=workers, max_retries=getattr(args, "max_retries", 3))
