"""Run a whole collection: shards -> executor -> crash-safe manifest, shard log and dataset card.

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

import json
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.collect.card import write_card
from vlaad_plugin.collect.config import CollectConfig
from vlaad_plugin.collect.shards import make_shards, shard_task, shard_to_dict
from vlaad_plugin.data.manifest import ClipRecord, ManifestWriter

__all__ = ["collect", "CollectSummary", "LocalExecutor", "SerialExecutor", "Executor"]

Executor = Callable[[Callable, Iterable], Iterator]
"""``executor(fn, items)`` -> iterator of ``fn(item)`` results **in the order of items**."""


class SerialExecutor:
    """Runs shards one after another in this process."""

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
        import multiprocessing as mp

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
    cfg_path = out / "collect_config.json"
    manifest_path = out / "manifest.jsonl"
    if resume and cfg_path.exists():
        previous = json.loads(cfg_path.read_text())
        if previous != config.to_dict():
            changed = sorted(
                k
                for k in set(previous) | set(config.to_dict())
                if previous.get(k) != config.to_dict().get(k)
            )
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
            import shutil

            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)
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
        from tqdm import tqdm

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
