"""Run collection / evaluation shards on Ray, behind the `concurrent.futures.Executor` interface.

```python
from vlaad_plugin.distributed import RayExecutor
from vlaad_plugin.collect import PRESETS, collect
from vlaad_plugin.closedloop.rollout import evaluate
with RayExecutor(address="auto", max_retries=3) as ex:           # address=None: a local Ray
    collect(PRESETS["quick"], "runs/quick", executor=ex)          # executor(fn, items), in order
    rows = evaluate(agents, routes, seeds, executor=ex)
    futures = [ex.submit(fn, shard) for shard in shards]         # or as a concurrent.futures pool
```

One Ray task per shard ((scenario, seed) for collection, (route, seed) for evaluation). A worker
writes its shard's frames with the atomic frame writer and *returns* its records; the driver
appends them through `ManifestWriter` (one whole fsynced line each) once the shard is complete. So
a worker lost mid-shard (killed, OOM, node gone) loses only that unfinished shard: Ray re-runs it
(``max_retries``; frames are rewritten under the same names, atomically) and no partial shard ever
reaches the manifest. Results reach the driver in shard order whatever the completion order
(``executor(fn, items)`` yields in item order; `run_shards` defaults to ``order="shard"``), so
any executor and any number of workers give a byte-identical manifest for the same shards and
seeds (checked in ``tests/test_distributed.py`` with a worker SIGKILLed mid-shard).

Task functions and their arguments travel through Ray's in-memory serialisation (cloudpickle) —
the transport between our own processes, never a file loaded from disk.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import math
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "EXECUTOR_KINDS",
    "RayExecutor",
    "add_executor_arguments",
    "executor_from_args",
    "run_shards",
]

EXECUTOR_KINDS = ("process", "ray")
_ORDERS = ("shard", "completion")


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

        The calling convention of `vlaad_plugin.collect.runner` and
        `vlaad_plugin.closedloop.rollout` executors: all items are scheduled at once (at most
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


def run_shards(
    fn: Callable[[Any], Any],
    shards: Sequence[Any] | Iterable[Any],
    *,
    executor: cf.Executor | None = None,
    manifest: str | Path | None = None,
    resume: bool = True,
    order: str = "shard",
    skip: Callable[[Any], bool] | None = None,
    progress: bool = True,
    desc: str = "shards",
) -> list[Any]:
    """Run ``fn(shard)`` for every shard, one task each, and write records as shards complete.

    Args:
        fn: a picklable callable (module-level function or `functools.partial` of one), e.g.
            ``partial(collect_shard, config, out_dir=out)``; it returns the shard's records
            (a list of `ClipRecord`) when ``manifest`` is given, anything otherwise.
        shards: the shards, e.g. ``[("highway", 0), ("merge", 0), ...]``.
        executor: where to run (None: in this process, one shard after another).
        manifest: append each completed shard's records through `ManifestWriter` here; ids already
            present (``resume``) are not appended again, so a re-run fills in only what is missing.
        resume: continue an existing manifest (else an existing non-empty one is an error).
        order: ``"shard"`` writes shards in the given order (a completed shard waits for the ones
            before it), so the manifest is identical whatever the executor; ``"completion"``
            writes each shard as soon as it ends.
        skip: ``skip(shard) -> True`` leaves a shard out (e.g. already complete on disk).
        progress: a tqdm bar over shards, with the records written so far.
        desc: the bar's label.

    Returns:
        ``fn``'s result per shard, in shard order (None for skipped shards).

    Raises:
        RuntimeError: some shards failed (after Ray's retries); the others were written, and a
            re-run with ``resume=True`` redoes only the missing ones. The first failure is chained.
    """
    if order not in _ORDERS:
        raise ValueError(f"order: expected one of {_ORDERS}, got {order!r}")
    if not callable(fn):
        raise TypeError(f"fn: expected a callable taking one shard, got {type(fn).__name__}")
    if executor is not None and not isinstance(executor, cf.Executor):
        raise TypeError(
            f"executor: expected a concurrent.futures.Executor (e.g. RayExecutor, "
            f"ProcessPoolExecutor) or None, got {type(executor).__name__}"
        )
    shards = list(shards)
    writer = None
    if manifest is not None:
        from vlaad_plugin.data import ManifestWriter

        writer = ManifestWriter(manifest, resume=resume)
    results: list[Any] = [None] * len(shards)
    done: dict[int, Any] = {}
    failures: list[tuple[int, BaseException]] = []
    failed: set[int] = set()
    todo = [i for i, s in enumerate(shards) if skip is None or not skip(s)]
    skipped = set(range(len(shards))) - set(todo)
    next_write = 0
    written = 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc=desc, unit="shard")

    def write(i: int) -> None:
        nonlocal written
        res = done.pop(i)
        results[i] = res
        if writer is not None and res is not None:
            for rec in res:
                if rec.clip_id not in writer:
                    writer.append(rec)
                    written += 1

    def flush() -> None:
        nonlocal next_write
        while next_write < len(shards):
            i = next_write
            if i in skipped or i in failed:
                next_write += 1
            elif i in done:
                write(i)
                next_write += 1
            else:
                return

    def finished(i: int, res: Any) -> None:
        done[i] = res
        if order == "completion":
            write(i)
        else:
            flush()
        if bar is not None:
            bar.update(1)
            bar.set_postfix(records=written, failed=len(failures))

    try:
        if executor is None:
            for i in todo:
                try:
                    finished(i, fn(shards[i]))
                except Exception as exc:
                    failures.append((i, exc))
                    failed.add(i)
                    flush()
        else:
            futures = {executor.submit(fn, shards[i]): i for i in todo}
            for fut in cf.as_completed(futures):
                i = futures[fut]
                exc = fut.exception()
                if exc is not None:
                    failures.append((i, exc))
                    failed.add(i)
                    flush()
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(records=written, failed=len(failures))
                    continue
                finished(i, fut.result())
        flush()
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    if failures:
        failures.sort(key=lambda f: f[0])
        names = ", ".join(repr(shards[i]) for i, _ in failures[:5])
        more = f" (+{len(failures) - 5} more)" if len(failures) > 5 else ""
        raise RuntimeError(
            f"{len(failures)} of {len(todo)} shards failed: {names}{more}; the other shards were "
            "written — re-run with resume to redo only the missing ones"
        ) from failures[0][1]
    return results
