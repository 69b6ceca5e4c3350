"""Embedding cache: run the frozen backbone once per clip and per snippet, then train heads for
any number of epochs, seeds and variants without touching the backbone again.

One safetensors file per (manifest, backbone, window) key, named by the key, holding:

- ``clip_embeds`` ``(N, P)``: the clip-level window (K frames sampled uniformly over the clip),
- ``snippet_embeds`` ``(S, P)`` with ``snippet_offsets`` ``(N + 1,)``: the clip's bag of snippets
  (the K-frame windows RiskToken scores, every ``stride`` frames; see `vlaad_plugin.windows`),
- metadata: the key's parts and the clip ids, re-checked on load.

The manifest part of the key hashes the manifest bytes and each clip file's size and mtime; the
backbone part hashes the video encoder's weights, its X-CLIP config and the preprocessing. When
either changes the key changes, so a stale file is never read. Caption embeddings live in their own
file keyed by the text encoder and the caption strings (they do not depend on the video backbone).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from tqdm.auto import tqdm

from vlaad_plugin._io import atomic_write_bytes
from vlaad_plugin.data import load_clip, read_manifest
from vlaad_plugin.windows import causal_window, snippet_starts

__all__ = [
    "CachedEmbeddings",
    "LoadedManifest",
    "load_manifest",
    "clip_window_indices",
    "manifest_hash",
    "backbone_hash",
    "embedding_cache",
    "caption_cache",
]

CACHE_FORMAT = "vlaad-embedding-cache-v1"


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(
        path, save({k: v.contiguous() for k, v in tensors.items()}, metadata=metadata)
    )


def _read(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]] | None:
    """Tensors + metadata of a cache file, or None when it is unreadable (then recomputed)."""
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = dict(fh.metadata() or {})
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - not a dict
    except (SafetensorError, OSError, ValueError) as err:
        warnings.warn(f"ignoring unreadable cache file {path}: {err}", stacklevel=3)
        return None
    return tensors, meta


# ---------------------------------------------------------------------------------------- data


@dataclass(frozen=True)
class LoadedManifest:
    """A manifest's records, where they live and their 1-based line numbers."""

    path: Path
    records: list  # list[ClipRecord]
    lines: dict[str, int]  # clip_id -> manifest line
    skipped_lines: list[str] = field(default_factory=list)  # bad lines skipped with skip_bad

    @property
    def root(self) -> Path:
        return self.path.parent


def load_manifest(path: str | os.PathLike, *, skip_bad: bool = False) -> LoadedManifest:
    """Read a manifest with `vlaad_plugin.data.read_manifest` and note each clip's line number."""
    path = Path(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        records = read_manifest(path, skip_bad=skip_bad)
    skipped = [str(w.message) for w in caught if "skipping" in str(w.message)]
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not records:
        raise ValueError(f"{path}: the manifest has no clips ({len(skipped)} bad lines skipped)")
    lines: dict[str, int] = {}
    with open(path, encoding="utf-8") as fh:
        for no, text in enumerate(fh, start=1):
            try:
                cid = json.loads(text).get("clip_id")
            except (json.JSONDecodeError, AttributeError):
                continue
            if isinstance(cid, str) and cid not in lines:
                lines[cid] = no
    return LoadedManifest(path=path, records=records, lines=lines, skipped_lines=skipped)


def clip_window_indices(length: int, num_frames: int) -> np.ndarray:
    """The clip-level window: ``num_frames`` indices spread uniformly over ``length`` frames."""
    if length < 1:
        raise ValueError(f"a clip needs at least one frame, got {length}")
    return np.linspace(0, length - 1, num_frames).round().astype(np.int64)


def pad_to_window(frames: np.ndarray, num_frames: int) -> np.ndarray:
    """Left-pad a clip shorter than one window with its first frame (RiskToken's warm-up rule)."""
    if len(frames) >= num_frames:
        return frames
    return causal_window(frames, num_frames)


def manifest_hash(manifest: LoadedManifest) -> str:
    """sha256 of the manifest bytes and of every clip file's (path, size, mtime)."""
    h = hashlib.sha256(manifest.path.read_bytes())
    for rec in manifest.records:
        p = manifest.root / rec.frames
        try:
            if p.is_dir():
                st = [(c.name, c.stat().st_size, c.stat().st_mtime_ns) for c in sorted(p.iterdir())]
            else:
                s = p.stat()
                st = [(p.name, s.st_size, s.st_mtime_ns)]
        except OSError:
            st = [("missing",)]
        h.update(json.dumps([rec.clip_id, rec.frames, st]).encode())
    return h.hexdigest()


def backbone_hash(scorer) -> str:
    """sha256 of the video encoder's weights, its X-CLIP config and the preprocessing."""
    cfg = scorer.config
    h = hashlib.sha256(
        json.dumps(
            [
                cfg.xclip,
                cfg.image_size,
                list(cfg.image_mean),
                list(cfg.image_std),
                cfg.wide_frames,
            ],
            sort_keys=True,
        ).encode()
    )
    for name, tensor in sorted(scorer.video_encoder.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


@dataclass
class CachedEmbeddings:
    """Video embeddings of every clip of a manifest under one frozen backbone.

    Attributes:
        clip_ids: the clips, in manifest order (bad clips skipped with ``skip_bad``).
        clip_embeds: ``(N, P)`` clip-level embeddings.
        snippet_embeds: ``(S, P)`` all snippets, clip after clip.
        snippet_offsets: ``(N + 1,)`` clip i owns snippets ``offsets[i]:offsets[i+1]``.
        num_frames: per clip, its frame count (for snippet times).
        skipped: clip id -> reason, for clips that could not be read.
        hit: True when loaded from disk.
        path: the cache file.
        backbone_calls: windows run through the backbone to build it (0 on a hit).
    """

    clip_ids: list[str]
    clip_embeds: torch.Tensor
    snippet_embeds: torch.Tensor
    snippet_offsets: torch.Tensor
    num_frames: list[int]
    skipped: dict[str, str]
    hit: bool
    path: Path
    backbone_calls: int = 0

    def bag(self, i: int) -> torch.Tensor:
        """``(T_i, P)`` snippet embeddings of clip ``i``."""
        return self.snippet_embeds[self.snippet_offsets[i] : self.snippet_offsets[i + 1]]

    def padded_bags(self, index: Sequence[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Bags as a padded ``(N, T_max, P)`` tensor and its ``(N, T_max)`` validity mask."""
        idx = range(len(self.clip_ids)) if index is None else index
        bags = [self.bag(i) for i in idx]
        t_max = max(b.shape[0] for b in bags)
        p = self.snippet_embeds.shape[1]
        out = torch.zeros(len(bags), t_max, p, dtype=self.snippet_embeds.dtype)
        mask = torch.zeros(len(bags), t_max, dtype=torch.bool)
        for k, b in enumerate(bags):
            out[k, : b.shape[0]] = b
            mask[k, : b.shape[0]] = True
        return out, mask


def _bad_clip_message(manifest: LoadedManifest, rec, err: Exception) -> str:
    line = manifest.lines.get(rec.clip_id)
    where = f"manifest line {line}" if line else "manifest"
    return f"{manifest.path}: {where} (clip {rec.clip_id!r}, frames {rec.frames!r}): {err}"


def embedding_cache(
    scorer,
    manifest: LoadedManifest,
    cache_dir: str | os.PathLike,
    *,
    stride: int | None = None,
    skip_bad: bool = False,
    batch_size: int = 32,
    progress: bool = True,
    frame_loader: Callable | None = None,
) -> CachedEmbeddings:
    """Load the embeddings of ``manifest`` under ``scorer``'s backbone, computing them if needed.

    Args:
        scorer: a `VLAADScorer` (its backbone is used frozen, whatever its trainable flag).
        manifest: from :func:`load_manifest`.
        cache_dir: folder of cache files.
        stride: snippet stride in frames (default ``scorer.config.snippet_stride``).
        skip_bad: skip clips whose frames cannot be read (counted in ``skipped``) instead of
            raising an error naming the manifest line and the path.
        batch_size: windows per backbone forward.
        progress: show a tqdm bar while embedding.
        frame_loader: ``(record, root) -> (L, H, W, 3) uint8``; default `vlaad_plugin.data.load_clip`.
    """
    k = scorer.config.num_frames
    stride = int(stride or scorer.config.snippet_stride)
    key_parts = {
        "format": CACHE_FORMAT,
        "manifest": manifest_hash(manifest),
        "backbone": backbone_hash(scorer),
        "num_frames": k,
        "stride": stride,
        "skip_bad": bool(skip_bad),
    }
    key = hashlib.sha256(json.dumps(key_parts, sort_keys=True).encode()).hexdigest()
    path = Path(cache_dir) / f"embeds-{key[:24]}.safetensors"
    hit = _cache_hit(path, key)
    if hit is not None:
        return hit
    bar = None
    if progress:
        bar = tqdm(total=len(manifest.records), desc="embedding clips", unit="clip", leave=False)
    was_training = scorer.training
    scorer.eval()
    try:
        with torch.inference_mode():
            run = _embed_manifest(scorer, manifest, stride, skip_bad, batch_size,
                                  frame_loader or load_clip, bar)  # fmt: skip
    finally:
        scorer.train(was_training)
        if bar is not None:
            bar.close()
    if not run.clip_ids:
        raise ValueError(f"{manifest.path}: no readable clips ({len(run.skipped)} skipped)")
    result = run.assemble(path)
    meta = {
        "format": CACHE_FORMAT,
        "key": key,
        "key_parts": json.dumps(key_parts, sort_keys=True),
        "manifest_path": str(manifest.path),
        "clip_ids": json.dumps(run.clip_ids),
        "num_frames": json.dumps(run.lengths),
        "skipped": json.dumps(run.skipped),
    }
    _atomic_save(
        {
            "clip_embeds": result.clip_embeds,
            "snippet_embeds": result.snippet_embeds,
            "snippet_offsets": result.snippet_offsets,
        },
        path,
        meta,
    )
    return result


def _cache_hit(path: Path, key: str) -> CachedEmbeddings | None:
    """The cache file at ``path`` if it exists, is readable and was written under ``key``."""
    loaded = _read(path) if path.is_file() else None
    if loaded is None:
        return None
    tensors, meta = loaded
    if meta.get("key") != key:
        return None
    return CachedEmbeddings(
        clip_ids=json.loads(meta["clip_ids"]),
        clip_embeds=tensors["clip_embeds"],
        snippet_embeds=tensors["snippet_embeds"],
        snippet_offsets=tensors["snippet_offsets"],
        num_frames=json.loads(meta["num_frames"]),
        skipped=json.loads(meta["skipped"]),
        hit=True,
        path=path,
    )


@dataclass
class _EmbeddingRun:
    """What one pass of the backbone over a manifest produced, before assembly."""

    clip_ids: list[str] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    plan: list[tuple[int, int]] = field(default_factory=list)  # per clip: (windows, snippets)
    outputs: list[torch.Tensor] = field(default_factory=list)  # (b, P) per backbone forward
    calls: int = 0

    def assemble(self, path: Path) -> CachedEmbeddings:
        """Split the forwards' rows back into per-clip window and snippet embeddings."""
        flat = torch.cat(self.outputs)  # (total windows, P)
        clip_embeds, snippet_chunks, offsets = [], [], [0]
        pos = 0
        for n_win, n_snip in self.plan:
            clip_embeds.append(flat[pos])
            snippet_chunks.append(flat[pos + 1 : pos + n_win])
            offsets.append(offsets[-1] + n_snip)
            pos += n_win
        return CachedEmbeddings(
            clip_ids=self.clip_ids,
            clip_embeds=torch.stack(clip_embeds),
            snippet_embeds=torch.cat(snippet_chunks),
            snippet_offsets=torch.tensor(offsets, dtype=torch.int64),
            num_frames=self.lengths,
            skipped=self.skipped,
            hit=False,
            path=path,
            backbone_calls=self.calls,
        )


def _embed_manifest(scorer, manifest, stride, skip_bad, batch_size, frame_loader, bar):
    """Per clip in manifest order: its clip window then its snippets, in batched forwards."""
    k = scorer.config.num_frames
    run = _EmbeddingRun()
    pending: list[np.ndarray] = []  # windows waiting for a batched forward

    def flush() -> None:
        if pending:
            batch = np.stack(pending)  # (b, K, H, W, 3)
            run.outputs.append(scorer.embed_clips(batch).detach().float().cpu())  # (b, P)
            run.calls += len(pending)
            pending.clear()

    for rec in manifest.records:
        try:
            frames = frame_loader(rec, manifest.root)
        except (ValueError, OSError) as err:
            msg = _bad_clip_message(manifest, rec, err)
            if not skip_bad:
                raise ValueError(msg + " (pass --skip-bad to skip unreadable clips)") from None
            run.skipped[rec.clip_id] = str(err)
            if bar is not None:
                bar.update(1)
            continue
        frames = pad_to_window(frames, k)
        windows = [frames[clip_window_indices(len(frames), k)]]
        starts = snippet_starts(len(frames), k, stride)
        windows.extend(frames[s : s + k] for s in starts)
        run.clip_ids.append(rec.clip_id)
        run.lengths.append(int(len(frames)))
        run.plan.append((len(windows), len(starts)))
        for w in windows:
            if pending and pending[0].shape != w.shape:  # cameras of other frame sizes
                flush()
            pending.append(w)
            if len(pending) >= batch_size:
                flush()
        if bar is not None:
            bar.update(1)
    flush()
    return run


def caption_cache(
    captions: Sequence[str],
    encoder_id: str,
    encode: Callable[[list[str]], torch.Tensor],
    cache_dir: str | os.PathLike,
) -> torch.Tensor:
    """``(N, D)`` caption embeddings, each unique caption encoded once and cached on disk.

    Args:
        captions: one caption per clip.
        encoder_id: identifies the text encoder (part of the key).
        encode: ``list[str] -> (n, D)`` tensor (e.g. ``MiniLMTextEncoder().encode``).
        cache_dir: folder of cache files.
    """
    unique = sorted(set(captions))
    key = hashlib.sha256(json.dumps([CACHE_FORMAT, encoder_id, unique]).encode()).hexdigest()
    path = Path(cache_dir) / f"captions-{key[:24]}.safetensors"
    table = None
    if path.is_file():
        loaded = _read(path)
        if loaded is not None and loaded[1].get("key") == key:
            table = loaded[0]["caption_embeds"]
    if table is None:
        table = encode(unique).detach().float().cpu()  # (U, D)
        if table.shape[0] != len(unique):
            raise ValueError(
                f"text encoder returned {table.shape[0]} embeddings for {len(unique)} captions"
            )
        _atomic_save({"caption_embeds": table}, path, {"key": key, "encoder": encoder_id})
    index = {c: i for i, c in enumerate(unique)}
    return table[torch.tensor([index[c] for c in captions], dtype=torch.int64)]  # (N, D)
