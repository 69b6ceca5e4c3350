"""Run a whole collection: shards -> executor -> crash-safe manifest, shard log and dataset card.

`collect` runs a `CollectConfig`'s shards through any ``executor(fn, items)``
(`vlaad_plugin.executors`); `run_shards` is the lower-level loop over a
`concurrent.futures.Executor` (e.g. `RayExecutor`): failed shards are reported together, the others
written, and records reach the manifest in shard order whatever the completion order.

Output folder::

    manifest.jsonl        one ClipRecord per line (vlaad_plugin.data)
    clips/<clip_id>.avi   lossless frames of each clip
    shards.jsonl          one line per finished shard (its clip ids and counters): the resume log
    collect_config.json   the exact CollectConfig (a resume must use the same one)
    DATASET.md            the dataset card

Crash safety: frames are written atomically before their manifest lines; manifest lines and shard
lines are whole-line appends with fsync, and a torn last line is truncated on resume. Shards are
deterministic and consumed in order, so ``--resume`` re-runs only unfinished shards, skips clip ids
already in the manifest, and produces exactly the manifest an uninterrupted run would have.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm
from tqdm.auto import tqdm as auto_tqdm

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.collect.card import write_card
from vlaad_plugin.collect.config import CollectConfig
from vlaad_plugin.collect.shards import make_shards, shard_task, shard_to_dict
from vlaad_plugin.data.manifest import ClipRecord, ManifestWriter
from vlaad_plugin.executors import Executor, LocalExecutor

__all__ = ["collect", "CollectSummary", "run_shards"]

_ORDERS = ("shard", "completion")


@dataclass(frozen=True)
class CollectSummary:
    """What a `collect` call did."""

    out_dir: str
    shards_total: int
    shards_run: int
    clips_written: int
    clips_total: int
    wall_s: float
    frames_simulated: int


class _JsonlLog:
    """Append-only JSONL with whole-line fsynced appends and torn-tail repair (the shard log)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: dict[str, dict] = {}
        if path.exists():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):
                with open(path, "rb+") as fh:
                    fh.truncate(data.rfind(b"\n") + 1)
            for line_no, line in enumerate(path.read_text().splitlines(), start=1):
                if not line.strip():
                    continue
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}: line {line_no}: invalid JSON ({exc.msg})") from None
                self.entries[entry["shard_id"]] = entry
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, entry: dict) -> None:
        data = (json.dumps(entry, sort_keys=True) + "\n").encode()
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]
        os.fsync(self._fd)
        self.entries[entry["shard_id"]] = entry

    def close(self) -> None:
        os.close(self._fd)


def _write_json_atomic(path: Path, obj) -> None:
    atomic_write_json(path, obj, indent=2, sort_keys=True)


def _prepare_folder(out: Path, config: CollectConfig, resume: bool) -> None:
    """Refuse a resume under another config (or a fresh run over clips); write the config;
    on resume, remove the clip being written when the previous run was killed."""
    cfg_path = out / "collect_config.json"
    manifest_path = out / "manifest.jsonl"
    if resume and cfg_path.exists():
        changed = config.differing_fields(json.loads(cfg_path.read_text()))
        if changed:
            raise ValueError(
                f"--resume: {cfg_path} was written by a different config (fields {changed} differ); "
                "resume with the same preset/options or collect into a new folder"
            )
    elif not resume and (manifest_path.exists() and manifest_path.stat().st_size > 0):
        raise FileExistsError(
            f"{manifest_path} already has clips: pass resume=True (--resume) or choose an empty folder"
        )
    _write_json_atomic(cfg_path, config.to_dict())
    for stale in (out / "clips").glob(".*.tmp-*") if resume else ():
        # a clip being written when the previous run was killed (never in the manifest)
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)


def collect(
    config: CollectConfig,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    workers: int = 1,
    executor: Executor | None = None,
    progress: bool = True,
    max_shards: int | None = None,
) -> CollectSummary:
    """Collect a dataset into ``out_dir`` (see the module docstring for the layout).

    Args:
        config: what to collect.
        out_dir: output folder.
        resume: continue an interrupted collection in ``out_dir`` (same config required).
        workers: worker processes of the default `LocalExecutor`.
        executor: any ``executor(fn, items)`` returning results in order (e.g. a Ray one).
        progress: show a tqdm progress bar on stderr.
        max_shards: stop after this many shards (benchmarks).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.jsonl"
    _prepare_folder(out, config, resume)
    writer = ManifestWriter(manifest_path, resume=resume)
    shard_log = _JsonlLog(out / "shards.jsonl")
    shards = make_shards(config)
    todo = [s for s in shards if s.shard_id not in shard_log.entries]
    if max_shards is not None:
        todo = todo[:max_shards]
    executor = executor or LocalExecutor(workers)
    t0 = time.perf_counter()
    written = 0
    frames = 0
    bar = None
    if progress:
        bar = tqdm(
            total=len(shards),
            initial=len(shards) - len(todo),
            desc="collect",
            unit="shard",
            file=sys.stderr,
            dynamic_ncols=True,
        )
    cfg_d = config.to_dict()
    try:
        tasks = ((cfg_d, shard_to_dict(s), str(out)) for s in todo)
        for result in executor(shard_task, tasks):
            for line in result["records"]:
                rec = ClipRecord.from_json(line)
                if rec.clip_id not in writer:
                    writer.append(rec)
                    written += 1
            frames += int(result["stats"].get("episode_frames", 0))
            shard_log.append(
                {
                    "shard_id": result["shard_id"],
                    "clips": [r["clip_id"] for r in result["records"]],
                    "stats": result["stats"],
                }
            )
            if bar is not None:
                bar.update(1)
                bar.set_postfix(clips=len(writer))
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        shard_log.close()
    wall = time.perf_counter() - t0
    if max_shards is None:
        write_card(out, config, shard_log.entries)
    return CollectSummary(
        out_dir=str(out),
        shards_total=len(shards),
        shards_run=len(todo),
        clips_written=written,
        clips_total=len(writer),
        wall_s=round(wall, 2),
        frames_simulated=frames,
    )


class _ShardResults:
    """`run_shards`' bookkeeping: results per shard, failures, and the manifest writes (in shard
    order — a finished shard waits for the ones before it — or as shards complete)."""

    def __init__(self, n: int, skipped: set[int], writer, order: str, bar) -> None:
        self.results: list[Any] = [None] * n
        self.done: dict[int, Any] = {}
        self.failures: list[tuple[int, BaseException]] = []
        self.failed: set[int] = set()
        self.skipped = skipped
        self.writer, self.order, self.bar = writer, order, bar
        self.next_write = 0
        self.written = 0

    def _write(self, i: int) -> None:
        res = self.done.pop(i)
        self.results[i] = res
        if self.writer is not None and res is not None:
            for rec in res:
                if rec.clip_id not in self.writer:
                    self.writer.append(rec)
                    self.written += 1

    def flush(self) -> None:
        """Write every finished shard whose predecessors are all written, failed or skipped."""
        while self.next_write < len(self.results):
            i = self.next_write
            if i in self.skipped or i in self.failed:
                self.next_write += 1
            elif i in self.done:
                self._write(i)
                self.next_write += 1
            else:
                return

    def _tick(self) -> None:
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(records=self.written, failed=len(self.failures))

    def finished(self, i: int, res: Any) -> None:
        """Shard ``i`` returned ``res``."""
        self.done[i] = res
        if self.order == "completion":
            self._write(i)
        else:
            self.flush()
        self._tick()

    def fail(self, i: int, exc: BaseException, *, tick: bool) -> None:
        """Shard ``i`` raised ``exc`` (the shards after it may be written now)."""
        self.failures.append((i, exc))
        self.failed.add(i)
        self.flush()
        if tick:
            self._tick()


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
    writer = ManifestWriter(manifest, resume=resume) if manifest is not None else None
    todo = [i for i, s in enumerate(shards) if skip is None or not skip(s)]
    bar = auto_tqdm(total=len(todo), desc=desc, unit="shard") if progress else None
    out = _ShardResults(len(shards), set(range(len(shards))) - set(todo), writer, order, bar)
    try:
        if executor is None:
            for i in todo:
                try:
                    out.finished(i, fn(shards[i]))
                except Exception as exc:
                    out.fail(i, exc, tick=False)
        else:
            futures = {executor.submit(fn, shards[i]): i for i in todo}
            for fut in cf.as_completed(futures):
                i = futures[fut]
                exc = fut.exception()
                if exc is not None:
                    out.fail(i, exc, tick=True)
                    continue
                out.finished(i, fut.result())
        out.flush()
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    failures = sorted(out.failures, key=lambda f: f[0])
    if failures:
        names = ", ".join(repr(shards[i]) for i, _ in failures[:5])
        more = f" (+{len(failures) - 5} more)" if len(failures) > 5 else ""
        raise RuntimeError(
            f"{len(failures)} of {len(todo)} shards failed: {names}{more}; the other shards were "
            "written — re-run with resume to redo only the missing ones"
        ) from failures[0][1]
    return out.results
