"""Measure the `FrameStats` a trained scorer records: its training frames and window embeddings.

`save_final_scorer` calls `training_frame_stats` so a checkpoint says which camera it knows and
`RiskToken` can warn on foreign frames (`vlaad_plugin.frames`). Deterministic (evenly spaced clips,
no RNG), so it changes no training result.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from vlaad_plugin.data import load_clip
from vlaad_plugin.data.manifest import SIM_SOURCE, STOCK_ENV_SOURCE
from vlaad_plugin.frames import FrameStats
from vlaad_plugin.training.cache import CachedEmbeddings, load_manifest

__all__ = ["training_frame_stats", "describe_source"]


def describe_source(records) -> str:
    """What the frames of ``records`` are, for messages ("top-down renders of vlaad_plugin.sim")."""
    sources = sorted({r.source or "unknown" for r in records})
    if sources == [SIM_SOURCE]:
        return "top-down renders of vlaad_plugin.sim"
    if sources == [SIM_SOURCE + "-stock"]:  # `vlaad collect --set camera=stock` / mixed
        return "stock highway-env renders of vlaad_plugin.sim"
    if sources == [STOCK_ENV_SOURCE]:  # `vlaad collect-stock`
        return "stock highway-env renders of highway-env's own envs"
    return "frames from " + ", ".join(sources)


def training_frame_stats(
    manifest: str | os.PathLike, cache: CachedEmbeddings, *, max_clips: int = 16
) -> FrameStats | None:
    """`FrameStats` of the training split: pixels of up to ``max_clips`` evenly spaced clips,
    embeddings of every training snippet in ``cache``; None (with a warning) if no clip loads."""
    man = load_manifest(manifest)
    index = {cid: i for i, cid in enumerate(cache.clip_ids)}
    train = [r for r in man.records if r.split == "train" and r.clip_id in index]
    train = train or [r for r in man.records if r.clip_id in index]
    picks = np.unique(np.linspace(0, len(train) - 1, min(max_clips, len(train))).round()).astype(
        int
    )
    families: dict[tuple[str, tuple[int, int]], list[np.ndarray]] = {}
    for i in picks:
        try:
            clip = load_clip(train[i], man.root)  # (L, H, W, 3) uint8
        except (ValueError, OSError):
            continue
        key = (describe_source([train[i]]), clip.shape[1:3])  # one family per camera and size
        families.setdefault(key, []).append(clip)
    if not families:
        warnings.warn(
            f"{man.path}: no frame statistics recorded (no clip loaded); RiskToken will not "
            "check arriving frames",
            stacklevel=2,
        )
        return None
    bags = [cache.bag(index[r.clip_id]) for r in train]  # (T_i, P) each
    embeddings = np.concatenate([b.double().numpy() for b in bags]) if bags else None
    if len(families) == 1:  # one camera: the version-1 record, as before
        frames = np.concatenate(next(iter(families.values())))
        return FrameStats.measure(frames, embeddings, source=describe_source(train))
    groups = [(source, np.concatenate(clips)) for (source, _), clips in families.items()]
    return FrameStats.measure_families(groups, embeddings)
