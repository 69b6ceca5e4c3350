"""Scorer training under torch DDP (``torchrun``), the embedding cache sharded by rank.

```
# one process: the default path, no process group
python -m vlaad_plugin.distributed.ddp --manifest runs/quick/manifest.jsonl --backbone runs/s/backbone --out runs/ddp
# the same command on 2 processes (gloo); several nodes: --nnodes/--rdzv-endpoint
torchrun --standalone --nproc_per_node=2 -m vlaad_plugin.distributed.ddp --manifest ... --backbone ... --out ...
```

What is split across ranks:

1. **Embedding cache** (the expensive part: one frozen-backbone forward per clip window and per
   snippet). Rank r embeds clips ``r, r + W, r + 2W, ...`` of the manifest into its own shard file
   (reused when a rank restarts); the shards travel between ranks as safetensors bytes over
   ``all_gather``; the full cache is then written by the training code's own `embedding_cache`
   under the key a single-process run uses, so ``vlaad train`` / ``vlaad evaluate`` hit it.
2. **Head training**: every rank draws the same global batch (same seeded permutation); rank r
   back-propagates through samples ``r::W`` of it, DDP all-reduces the gradients. The loss is the
   single-process loss on the whole global batch (other ranks' rows enter it as constants), so
   in-batch negatives, the pos-weighted BCE and the uncertainty weighting are exactly those of
   single-process training; the adapter/detector gradients are scaled by W before DDP's mean, so
   the update equals the single-process one up to float rounding.

The frozen backbone is given (``--backbone``: a VLAAD scorer directory, e.g. ``RUN/backbone`` of a
``vlaad train`` run, or an X-CLIP checkpoint); training the offline default backbone itself stays
single-process (``vlaad train``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load, save
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.strict import StrictConfig, check_choice, check_int
from vlaad_plugin.training.cache import LoadedManifest, embedding_cache
from vlaad_plugin.training.heads import VARIANTS, TrainConfig, train_heads
from vlaad_plugin.training.trainer import ParallelHooks, train_scorer

__all__ = [
    "DistContext",
    "all_gather_bytes",
    "head_parallel",
    "init_distributed",
    "parallel_hooks",
    "shard_indices",
    "sharded_embedding_cache",
    "train_heads_ddp",
    "train_scorer_ddp",
    "add_arguments",
    "run",
    "main",
]


# ------------------------------------------------------------------------------- process group


@dataclass(frozen=True)
class DistContext(StrictConfig):
    """Where this process stands: rank, world size, and whether a process group is up."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None  # None: one process, no process group

    def __post_init__(self) -> None:
        check_int(self, "world_size", minimum=1)
        check_int(self, "rank", minimum=0, maximum=self.world_size - 1)
        check_int(self, "local_rank", minimum=0)
        check_choice(self, "backend", (None, "gloo"))

    @property
    def distributed(self) -> bool:
        return self.backend is not None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(
            f"environment {name}: expected an int (set by torchrun), got {raw!r}"
        ) from None


def init_distributed(backend: str | None = None) -> DistContext:
    """Join the process group torchrun describes (``RANK``/``WORLD_SIZE``/...), if any.

    Args:
        backend: ``"gloo"`` (the default and the only one supported: what crosses ranks are CPU
            tensors — embedding shards and the small heads' gradients).

    Returns:
        A `DistContext`; without torchrun's environment (or with ``WORLD_SIZE=1``) no process
        group is created and ``backend`` is None: the single-process default path.
    """
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local = _env_int("LOCAL_RANK", 0)
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"expected 0 <= RANK < WORLD_SIZE, got RANK={rank}, WORLD_SIZE={world}")
    if world == 1:
        return DistContext()
    backend = backend or "gloo"
    if backend != "gloo":
        raise ValueError(
            f"backend: expected 'gloo', got {backend!r} (heads train on CPU from cached "
            "embeddings; NCCL would need every exchanged tensor on a GPU)"
        )
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistContext(rank=rank, world_size=world, local_rank=local, backend=backend)


def shard_indices(n: int, rank: int, world_size: int) -> np.ndarray:
    """Indices ``rank, rank + world_size, ...`` below ``n`` (shards differ in size by at most 1)."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"expected 0 <= rank < world_size, got rank={rank}, world={world_size}")
    if n < 0:
        raise ValueError(f"n: expected >= 0, got {n}")
    return np.arange(rank, n, world_size, dtype=np.int64)


def all_gather_bytes(ctx: DistContext, payload: bytes) -> list[bytes]:
    """Every rank's ``payload`` (rank order), over the process group's all_gather."""
    if not ctx.distributed:
        return [payload]
    size = torch.tensor([len(payload)], dtype=torch.int64)
    sizes = [torch.zeros_like(size) for _ in range(ctx.world_size)]
    dist.all_gather(sizes, size)
    longest = int(max(s.item() for s in sizes))
    buf = torch.zeros(longest, dtype=torch.uint8)
    if payload:
        buf[: len(payload)] = torch.frombuffer(bytearray(payload), dtype=torch.uint8)
    bufs = [torch.zeros_like(buf) for _ in range(ctx.world_size)]
    dist.all_gather(bufs, buf)
    return [bytes(b[: int(s.item())].numpy().tobytes()) for b, s in zip(bufs, sizes, strict=True)]


# ----------------------------------------------------------------------- sharded embedding cache


class _ReplayScorer:
    """Stands in for the scorer inside `embedding_cache`: returns precomputed window embeddings.

    `embedding_cache` embeds, per clip in manifest order, the clip window then its snippets, in
    batches; this object hands back the gathered rows in that order, so the full cache file is
    written by the training code itself (same key, same format) without running the backbone.
    """

    def __init__(self, scorer, rows: torch.Tensor) -> None:
        self._scorer = scorer
        self._rows = rows  # (total windows, P)
        self.pos = 0
        self.config = scorer.config
        self.video_encoder = scorer.video_encoder
        self.training = False

    def eval(self):
        return self

    def train(self, mode: bool = True):
        return self

    def embed_clips(self, batch) -> torch.Tensor:
        n = len(batch)
        if self.pos + n > self._rows.shape[0]:
            raise RuntimeError("embedding replay out of rows: the shards do not cover the manifest")
        out = self._rows[self.pos : self.pos + n]
        self.pos += n
        return out


def _pack_shard(cache) -> bytes:
    meta = {"clip_ids": cache.clip_ids, "num_frames": cache.num_frames, "skipped": cache.skipped}
    tensors = {
        "clip_embeds": cache.clip_embeds.contiguous(),
        "snippet_embeds": cache.snippet_embeds.contiguous(),
        "snippet_offsets": cache.snippet_offsets.contiguous(),
        "meta_json": torch.frombuffer(bytearray(json.dumps(meta).encode()), dtype=torch.uint8),
    }
    return save(tensors)


def _unpack_shard(data: bytes) -> dict[str, Any]:
    t = load(data)
    meta = json.loads(bytes(t.pop("meta_json").numpy().tobytes()).decode())
    return {**t, **meta}


class _CacheMiss(Exception):
    """Raised by the probe's frame loader: the cache file is absent (not an error)."""


def _probe_loader(rec, root):
    raise _CacheMiss


def _cached(scorer, manifest, cache_dir: Path, skip_bad: bool):
    """The full cache if its file exists under the single-process key, else None (no compute)."""
    try:
        return embedding_cache(
            _ReplayScorer(scorer, torch.zeros(0)), manifest, cache_dir, skip_bad=skip_bad,
            progress=False, frame_loader=_probe_loader,
        )  # fmt: skip
    except _CacheMiss:
        return None


def sharded_embedding_cache(
    scorer,
    manifest,
    cache_dir: str | os.PathLike,
    ctx: DistContext,
    *,
    skip_bad: bool = False,
    progress: bool = False,
):
    """`vlaad_plugin.training.cache.embedding_cache`, with the backbone work split across ranks.

    Args:
        scorer: the `VLAADScorer` whose frozen backbone embeds the clips.
        manifest: a `LoadedManifest` (`vlaad_plugin.training.cache.load_manifest`).
        cache_dir: the cache folder (shared by the ranks of one node; per-rank shard files go to
            ``cache_dir/shards-of-<W>/``).
        ctx: from `init_distributed`.
        skip_bad: skip unreadable clips (as in `embedding_cache`).
        progress: tqdm on rank 0.

    Returns:
        The full `CachedEmbeddings`, identical on every rank, equal (to float rounding of batched
        forwards) to what a single process computes, and stored under the single-process key.
    """
    cache_dir = Path(cache_dir)
    if not ctx.distributed:
        return embedding_cache(scorer, manifest, cache_dir, skip_bad=skip_bad, progress=progress)
    # Already merged by an earlier run? (Collective decision: every rank must take the same path.)
    found = _cached(scorer, manifest, cache_dir, skip_bad)
    flags = all_gather_bytes(ctx, b"1" if found is not None else b"0")
    if all(f == b"1" for f in flags):
        return found
    mine = shard_indices(len(manifest.records), ctx.rank, ctx.world_size)
    shard = None
    if mine.size:
        sub = LoadedManifest(
            path=manifest.path,
            records=[manifest.records[i] for i in mine],
            lines=manifest.lines,
            skipped_lines=[],
        )
        try:
            shard = embedding_cache(
                scorer, sub, cache_dir / f"shards-of-{ctx.world_size}", skip_bad=skip_bad,
                progress=progress and ctx.is_main,
            )  # fmt: skip
        except ValueError as err:
            if not (skip_bad and "no readable clips" in str(err)):
                raise
    parts = all_gather_bytes(ctx, _pack_shard(shard) if shard is not None else b"")
    by_id: dict[str, tuple[torch.Tensor, torch.Tensor, int]] = {}
    skipped: set[str] = set()
    for data in parts:
        if not data:
            continue
        s = _unpack_shard(data)
        offs = s["snippet_offsets"]
        for k, cid in enumerate(s["clip_ids"]):
            bag = s["snippet_embeds"][offs[k] : offs[k + 1]]
            by_id[cid] = (s["clip_embeds"][k], bag, int(s["num_frames"][k]))
        skipped.update(s["skipped"])
    rows = []
    for rec in manifest.records:
        if rec.clip_id in by_id:
            clip, bag, _ = by_id[rec.clip_id]
            rows.append(clip[None])
            rows.append(bag)
    table = torch.cat(rows) if rows else torch.zeros(0)  # (total windows, P)

    def dummy_frames(rec, root):
        if rec.clip_id in skipped or rec.clip_id not in by_id:
            raise ValueError(f"clip {rec.clip_id!r} was unreadable on the rank that embedded it")
        return np.zeros((by_id[rec.clip_id][2], 1, 1, 3), dtype=np.uint8)  # (L, 1, 1, 3)

    if ctx.local_rank == 0:  # one writer per node (atomic), the others wait and read it
        replay = _ReplayScorer(scorer, table)
        embedding_cache(
            replay, manifest, cache_dir, skip_bad=skip_bad, progress=False,
            frame_loader=dummy_frames,
        )  # fmt: skip
        if replay.pos != table.shape[0]:
            raise RuntimeError(
                f"embedding replay used {replay.pos} of {table.shape[0]} rows: the shards and the "
                "manifest disagree"
            )
    ctx.barrier()
    full = embedding_cache(scorer, manifest, cache_dir, skip_bad=skip_bad, progress=False)
    if not full.hit:
        raise RuntimeError("the merged embedding cache was not found by its single-process key")
    return full


# --------------------------------------------------------------------------------- head training


class _Heads(nn.Module):
    """The trainable part of a scorer (adapter + detector), as the module DDP wraps."""

    def __init__(self, scorer) -> None:
        super().__init__()
        self.adapter = scorer.adapter
        self.detector = scorer.detector

    def forward(self, video_embeds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        adapted = self.adapter(video_embeds)  # (..., D)
        return adapted, self.detector(adapted).squeeze(-1)  # (..., D), (...)


class _ScaleGrad(torch.autograd.Function):
    """Identity forward; backward multiplies the gradient by ``factor``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, factor: float) -> torch.Tensor:
        ctx.factor = factor
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return grad * ctx.factor, None


def _split_forward(model, heads: _Heads, x: torch.Tensor, mine: torch.Tensor, world: int):
    """Heads on the global batch ``x`` (B, ...): gradients only through this rank's rows.

    This rank's rows go through ``model`` (the DDP wrapper) with their gradient scaled by
    ``world`` (DDP averages over ranks; the single-process gradient is the sum of the ranks'
    parts); the other rows are constants computed under no_grad.
    """
    idx_mine = torch.nonzero(mine).squeeze(-1)
    idx_other = torch.nonzero(~mine).squeeze(-1)
    a_mine, z_mine = model(x[idx_mine])  # (b_r, ..., D), (b_r, ...)
    if world > 1:
        a_mine, z_mine = (
            _ScaleGrad.apply(a_mine, float(world)),
            _ScaleGrad.apply(z_mine, float(world)),
        )
    if idx_other.numel() == 0:
        return a_mine, z_mine
    with torch.no_grad():
        a_other, z_other = heads(x[idx_other])
    inverse = torch.argsort(torch.cat([idx_mine, idx_other]))
    return torch.cat([a_mine, a_other])[inverse], torch.cat([z_mine, z_other])[inverse]


def head_parallel(ctx: DistContext) -> Callable:
    """`train_heads`'s ``parallel=`` hook for the ranks of ``ctx``.

    Each rank forwards the whole batch but keeps gradients only for its own rows
    (`_split_forward`); DDP averages them. With one process it is the same computation in the
    same order.
    """
    world, rank = ctx.world_size, ctx.rank

    def parallel(head, weighting):
        heads = _Heads(head)
        model: nn.Module = heads
        if ctx.distributed:
            model = DDP(heads)  # broadcasts rank 0's initial weights (already equal: same seed)

        def forward(x: torch.Tensor):
            mine = torch.arange(x.shape[0]) % world == rank  # this rank's rows of the batch
            return _split_forward(model, heads, x, mine, world)

        def after_backward() -> None:
            if weighting is None or not ctx.distributed:
                return
            # Replicated, not in DDP: every rank has the full-batch gradient already; averaging
            # keeps the copies bit-identical despite rounding differences.
            for p in weighting.parameters():
                dist.all_reduce(p.grad)
                p.grad /= world

        return forward, after_backward

    return parallel


def train_heads_ddp(scorer, data, splits, variant: str, seed: int, config, ctx: DistContext):
    """`vlaad_plugin.training.heads.train_heads`, data-parallel over the ranks of ``ctx``.

    Same arguments and result (`HeadResult`) as ``train_heads``, which runs the loop with
    `head_parallel` (``ctx``) as its ``parallel=`` hook.
    """
    return train_heads(scorer, data, splits, variant, seed, config, parallel=head_parallel(ctx))


def parallel_hooks(ctx: DistContext, timings: dict[str, float] | None = None) -> ParallelHooks:
    """`train_scorer`'s `ParallelHooks` for the ranks of ``ctx`` (sharded embedding cache, DDP
    heads, rank 0 writes); the embedding seconds go to ``timings["embedding"]`` if given."""

    def cache(scorer, manifest, cache_dir, *, skip_bad: bool, progress: bool):
        t = time.perf_counter()
        out = sharded_embedding_cache(scorer, manifest, cache_dir, ctx, skip_bad=skip_bad,
                                      progress=progress)  # fmt: skip
        if timings is not None:
            timings["embedding"] = time.perf_counter() - t
        return out

    return ParallelHooks(
        is_main=ctx.is_main,
        barrier=ctx.barrier,
        embedding_cache=cache,
        heads_parallel=head_parallel(ctx),
        provenance={"world_size": ctx.world_size},
    )


# ---------------------------------------------------------------------------------- entry point


def train_scorer_ddp(
    manifest: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    backbone: str | os.PathLike,
    variants: tuple[str, ...] = ("full",),
    mil: bool = True,
    epochs: int = 50,
    seed: int = 0,
    n_seeds: int = 1,
    train_config=None,
    cache_dir: str | os.PathLike | None = None,
    skip_bad: bool = False,
    plots: bool = False,
    progress: bool = True,
    ctx: DistContext | None = None,
) -> Path:
    """Train scorer heads on a frozen backbone, on as many processes as torchrun started.

    `vlaad_plugin.training.train_scorer` with this process group's `parallel_hooks`: rank 0
    writes a run directory in `vlaad train`'s format (the main scorer, ``heads/``,
    ``metrics.json``, ``table.md``, ``run.json``) plus ``ddp.json`` (world size, timings). Other
    arguments as in `train_scorer`.
    """
    ctx = ctx or init_distributed()
    t0 = time.perf_counter()
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown or not variants:
        raise ValueError(
            f"variants: expected a non-empty subset of {list(VARIANTS)}, got {list(variants)} "
            "(zero_shot needs no training: use `vlaad train`)"
        )
    timings: dict[str, float] = {}
    tcfg = replace(train_config or TrainConfig(), epochs=epochs)
    run_dir = train_scorer(
        manifest, out_dir, mil=mil, backbone=backbone, epochs=epochs, seed=seed, n_seeds=n_seeds,
        variants=tuple(variants), train_config=tcfg, cache_dir=cache_dir, skip_bad=skip_bad,
        plots=plots, progress=progress and ctx.is_main, export_counterpart=False,
        parallel=parallel_hooks(ctx, timings),
    )  # fmt: skip
    if ctx.is_main:
        run = json.loads((run_dir / "run.json").read_text())
        info = {
            "argv": sys.argv,
            "world_size": ctx.world_size,
            "backend": ctx.backend,
            "variants": run["variants"],
            "seeds": run["seeds"],
            "train_config": tcfg.to_dict(),
            "splits": run["splits"],
            "timings_s": {
                "embedding": timings.get("embedding", 0.0),
                "head_training": run["timings_s"]["head_training_total"],
                "total": time.perf_counter() - t0,
            },
            "torch": torch.__version__,
            "threads_per_process": torch.get_num_threads(),
        }
        atomic_write_json(run_dir / "ddp.json", info, indent=2, default=str)
    ctx.barrier()
    return run_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the DDP trainer (a subset of `vlaad train`'s, same names)."""
    parser.add_argument("--manifest", required=True, type=Path, help="clip manifest (JSONL)")
    parser.add_argument("--out", required=True, type=Path, help="run directory to write")
    parser.add_argument(
        "--backbone",
        required=True,
        type=Path,
        help="frozen backbone: a VLAAD scorer dir (e.g. RUN/backbone of `vlaad train`) or an "
        "X-CLIP checkpoint",
    )
    mil = parser.add_mutually_exclusive_group()
    mil.add_argument("--mil", dest="mil", action="store_true", default=True,
                     help="main scorer is VLAAD-MIL (default)")  # fmt: skip
    mil.add_argument("--no-mil", dest="mil", action="store_false", help="main scorer: clip-level")
    parser.add_argument(
        "--variants", default="full", help="comma-separated: no_text,no_adapter,no_mil,full"
    )
    parser.add_argument("--epochs", type=int, default=50, help="head-training epochs (paper: 50)")
    parser.add_argument(
        "--batch-size", type=int, default=256, help="GLOBAL head batch (paper: 256)"
    )
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam lr (paper: 1e-3)")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--seeds", type=int, default=1, help="number of head seeds")
    parser.add_argument("--cache-dir", type=Path, default=None, help="embedding cache folder")
    parser.add_argument("--skip-bad", action="store_true", help="skip unreadable clips")
    parser.add_argument("--plots", action="store_true", help="write PNG plots (rank 0)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    parser.add_argument("--backend", choices=("gloo",), default="gloo",
                        help="process-group backend (gloo: CPU tensors)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Entry point (also ``python -m vlaad_plugin.distributed.ddp`` / ``torchrun -m ...``)."""
    ctx = init_distributed(args.backend)
    try:
        cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr)
        variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
        out = train_scorer_ddp(
            args.manifest, args.out, backbone=args.backbone, variants=variants, mil=args.mil,
            epochs=args.epochs, seed=args.seed, n_seeds=args.seeds, train_config=cfg,
            cache_dir=args.cache_dir, skip_bad=args.skip_bad, plots=args.plots,
            progress=not args.no_progress, ctx=ctx,
        )  # fmt: skip
        if ctx.is_main:
            print(json.dumps({"run_dir": str(out), "world_size": ctx.world_size}))
    finally:
        if ctx.distributed:
            dist.destroy_process_group()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vlaad_plugin.distributed.ddp",
        description="train VLAAD scorer heads under torch DDP (run under torchrun for >1 process)",
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
