"""Training the offline default backbone end to end (the paper's simulated-data setting).

Without a backbone checkpoint, `vlaad_plugin.training.train_scorer` first trains the video encoder
of `ScorerConfig.embedded()` on the training split with a temporary adapter + detector
(:func:`train_backbone`), then freezes it and trains the heads on its cached embeddings.

Objectives (`BackboneTrainConfig.objective`): ``"detect"`` (the paper's, the default) and
``"anticipate"`` draw two windows per training clip; ``"causal"`` draws the token's own windows
(K consecutive frames ending at a frame of a whole training episode, `training.episodes`),
labelled by whether a collision follows within the horizon, balanced positive / negative;
``"oracle"`` draws the same windows with a dense soft target instead: the privileged oracle risk
(`vlaad_plugin.sim.oracle`, recorded at collection with ``record_oracle``) at the window's last
frame, half of each step from windows with a nonzero oracle risk. The oracle is a training
signal only (simulation-privileged, like a teacher): the scorer still sees frames alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from vlaad_plugin.data import load_clip
from vlaad_plugin.strict import StrictConfig, check_choice, check_float, check_int
from vlaad_plugin.training import losses as L
from vlaad_plugin.training.anticipation import window_labels
from vlaad_plugin.training.cache import LoadedManifest, clip_window_indices, pad_to_window
from vlaad_plugin.training.episodes import (
    causal_window_index,
    episode_oracle,
    load_episode_frames,
    stitch_episodes,
)
from vlaad_plugin.windows import snippet_starts

__all__ = [
    "BACKBONE_OBJECTIVES",
    "BackboneTrainConfig",
    "CausalWindows",
    "model_input_frames",
    "train_backbone",
]

BACKBONE_OBJECTIVES = ("detect", "anticipate", "causal", "oracle")
"""Values of `BackboneTrainConfig.objective` (``"detect"``: the paper's)."""


@dataclass(frozen=True)
class BackboneTrainConfig(StrictConfig):
    """Budget of the offline default backbone's training (the paper's simulated-data setting).

    Attributes:
        steps: optimiser steps (the budget knob: ~0.1 s per window forward+backward on 2 cores).
        batch_clips: clips per step; each gives two windows (the clip window and one snippet).
        lr: Adam learning rate of the video encoder (heads use 10x).
        weight_decay: Adam weight decay.
        objective: which snippet of a collision clip is its positive: ``"detect"`` (the
            paper's: one containing the collision frame) or ``"anticipate"`` (one ending within
            ``horizon_s`` before it, `vlaad_plugin.training.anticipation`); normal clips and
            the clip window are the same for both; or ``"causal"``: per step ``batch_clips``
            positive and ``batch_clips`` negative causal windows of whole training episodes
            (the windows the token scores; positive iff a collision follows within
            ``horizon_s`` after the last frame, windows at or after impact left out), each
            aligned to its episode's caption; or ``"oracle"``: the same windows, each with its
            last frame's recorded oracle risk in [0, 1] as a soft BCE target (``batch_clips``
            windows with a nonzero risk and ``batch_clips`` with zero risk per step; needs a
            collection made with ``record_oracle``).
        horizon_s: H for ``"anticipate"`` and ``"causal"``.
    """

    steps: int = 150
    batch_clips: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-4
    objective: str = "detect"
    horizon_s: float = 2.0

    def __post_init__(self) -> None:
        check_int(self, "steps", minimum=0, maximum=1_000_000)
        check_int(self, "batch_clips", minimum=1)
        check_float(self, "lr", minimum=0.0, inclusive=False)
        check_float(self, "lr", maximum=1.0)
        check_float(self, "weight_decay", minimum=0.0, maximum=1.0)
        check_choice(self, "objective", BACKBONE_OBJECTIVES)
        check_float(self, "horizon_s", minimum=0.0, inclusive=False)


def model_input_frames(scorer, frames: np.ndarray) -> torch.Tensor:
    """Frames ``(L, H, W, 3)`` uint8 resized once to the model input ``(L, S, S, 3)`` uint8 (the
    preprocessor then only normalises); frames already at the input size are kept as they are."""
    cfg = scorer.config
    t = torch.from_numpy(np.ascontiguousarray(frames))
    if t.shape[1:3] != (cfg.image_size, cfg.image_size):
        x = scorer.preprocess(t)  # (L, 3, S, S) normalised
        x = (x - scorer.preprocess.shift) / scorer.preprocess.scale
        t = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()
    return t


class CausalWindows:
    """The training episodes' frames (model input, uint8) and their causal windows, split into
    anticipation positives and negatives (the ``"causal"`` objective), or with ``oracle`` into
    windows with a nonzero / zero oracle risk at their last frame, the risk as the target (the
    ``"oracle"`` objective)."""

    def __init__(
        self,
        scorer,
        manifest,
        records,
        train_idx,
        horizon_s: float,
        skip_bad: bool,
        oracle: bool = False,
    ):
        k = scorer.config.num_frames
        picked = [records[i] for i in train_idx]
        row = {id(r): j for j, r in enumerate(picked)}  # record -> its row in train_idx
        self.frames: list[torch.Tensor] = []  # per episode (L, S, S, 3) uint8
        self.windows: list[torch.Tensor] = []  # per episode (L, K) frame indices
        self.caption_row: list[int] = []  # per episode: the clip whose caption it is aligned to
        self.bad: list[str] = []
        self.targets: list[np.ndarray] = []  # per episode (L,) float32 target of each window end
        pos, neg = [], []
        for ep in stitch_episodes(picked):
            risk = episode_oracle(ep) if oracle else None
            if oracle and risk is None:
                raise ValueError(
                    f"{manifest.path}: episode {ep.episode_id!r} has no recorded oracle risk; "
                    "the 'oracle' objective needs a collection made with --record-oracle"
                )
            try:
                frames = load_episode_frames(ep, manifest.root)
            except (ValueError, OSError) as err:
                if not skip_bad:
                    raise ValueError(
                        f"{manifest.path}: episode {ep.episode_id!r}: {err} "
                        "(pass --skip-bad to skip unreadable clips)"
                    ) from None
                self.bad.extend(r.clip_id for r, _ in ep.parts)
                continue
            e = len(self.frames)
            self.frames.append(model_input_frames(scorer, frames))
            self.windows.append(torch.from_numpy(causal_window_index(len(frames), k)))
            rec = next((r for r, _ in ep.parts if r.label == "collision"), ep.parts[0][0])
            self.caption_row.append(row[id(rec)])
            ends = np.arange(len(frames))
            labels, valid = window_labels(ends, ep.collision_frame, ep.fps, horizon_s)
            target = labels.astype(np.float32)
            if risk is not None:  # the oracle's risk, and "nonzero" as the stratum
                target = risk[: len(frames)]
                labels = (target > 0).astype(np.int8)
            self.targets.append(target)
            for t in ends[valid]:
                (pos if labels[t] else neg).append((e, int(t)))
        self.pos = np.asarray(pos, dtype=np.int64).reshape(-1, 2)  # (n_pos, 2) episode, end
        self.neg = np.asarray(neg, dtype=np.int64).reshape(-1, 2)
        if not len(self.pos) + len(self.neg):
            raise ValueError(f"{manifest.path}: no readable training episodes")

    def draw(self, rng: np.random.Generator, n: int):
        """``n`` positive and ``n`` negative windows (all from one class when the other is
        missing): ``(windows (2n, K, S, S, 3) uint8, targets (2n,), caption rows (2n,))``;
        targets are 0/1 labels, or the oracle risks with ``oracle``."""
        pools = [p for p in (self.pos, self.neg) if len(p)]
        per = 2 * n // len(pools)
        drawn = np.concatenate([p[rng.integers(0, len(p), per)] for p in pools])  # (2n, 2)
        x = torch.stack([self.frames[e][self.windows[e][t]] for e, t in drawn])  # (2n, K, S, S, 3)
        y = torch.tensor([float(self.targets[e][t]) for e, t in drawn])  # (2n,)
        rows = torch.tensor([self.caption_row[e] for e, _ in drawn])
        return x, y, rows


class _HeldClips:
    """Training clips decoded when first drawn, resized once to the model input (uint8), and
    kept in memory up to ``hold_bytes``; beyond that they are decoded again each time."""

    def __init__(
        self, scorer, manifest, records, train_idx, skip_bad: bool, hold_bytes: int, horizon=None
    ):
        self.scorer, self.manifest, self.records, self.train_idx = (
            scorer,
            manifest,
            records,
            train_idx,
        )
        self.skip_bad, self.hold_bytes = skip_bad, hold_bytes
        self.horizon_s = horizon  # None: positives contain the collision (detect)
        self.held: dict[int, tuple[torch.Tensor, np.ndarray]] = {}  # clip -> (frames, starts)
        self.held_bytes = 0
        self.bad: set[int] = set()

    def get(self, j: int) -> tuple[torch.Tensor, np.ndarray] | None:
        """Frames ``(L, S, S, 3)`` uint8 and snippet starts of clip ``j`` (None: unreadable)."""
        if j in self.held:
            return self.held[j]
        scorer, cfg = self.scorer, self.scorer.config
        k = cfg.num_frames
        rec = self.records[self.train_idx[j]]
        try:
            frames = pad_to_window(load_clip(rec, self.manifest.root), k)
        except (ValueError, OSError) as err:
            line = self.manifest.lines.get(rec.clip_id)
            msg = (
                f"{self.manifest.path}: manifest line {line} (clip {rec.clip_id!r}, "
                f"frames {rec.frames!r}): {err}"
            )
            if not self.skip_bad:
                raise ValueError(msg + " (pass --skip-bad to skip unreadable clips)") from None
            self.bad.add(j)
            return None
        t = model_input_frames(scorer, frames)
        starts = snippet_starts(len(frames), k, cfg.snippet_stride)
        cf = rec.collision_frame
        if rec.label == "collision" and cf is not None:
            if self.horizon_s is None:
                covering = starts[(starts <= cf) & (starts + k > cf)]
            else:  # anticipate: the window ends within the horizon before the collision
                lead = cf - (starts + k - 1)
                covering = starts[(lead > 0) & (lead <= self.horizon_s * (rec.fps or 4.0))]
            starts = covering if covering.size else starts
        if self.held_bytes + t.numel() <= self.hold_bytes:  # keep in memory up to the budget
            self.held[j] = (t, starts)
            self.held_bytes += t.numel()
        return t, starts


def _draw_batch(clips: _HeldClips, rng: np.random.Generator, n: int, batch_clips: int, k: int):
    """Two windows (clip window, one snippet) from each of up to ``batch_clips`` readable clips:
    (windows, picked clip indices)."""
    bad = clips.bad
    pool = np.setdiff1d(np.arange(n), np.fromiter(bad, dtype=np.int64, count=len(bad)))
    if pool.size == 0:
        raise ValueError(f"{clips.manifest.path}: no readable training clips")
    batch, picked = [], []
    for j in rng.permutation(pool)[: 2 * batch_clips]:
        got = clips.get(int(j))
        if got is None:
            continue
        frames, starts = got
        batch.append(frames[torch.as_tensor(clip_window_indices(len(frames), k))])
        s = int(rng.choice(starts))
        batch.append(frames[s : s + k])
        picked.append(int(j))
        if len(picked) == batch_clips:
            break
    return batch, picked


def _optimizer(scorer, weighting, config: BackboneTrainConfig) -> torch.optim.Adam:
    """Adam: the video encoder at ``lr``, the temporary heads and loss weights at 10x."""
    heads = list(scorer.adapter.parameters()) + list(scorer.detector.parameters())
    return torch.optim.Adam(
        [
            {"params": list(scorer.video_encoder.parameters()), "lr": config.lr},
            {"params": heads, "lr": config.lr * 10},
            {"params": list(weighting.parameters()), "lr": config.lr * 10, "weight_decay": 0.0},
        ],
        weight_decay=config.weight_decay,
    )


def _batch_source(scorer, manifest, records, train_idx, config, rng, skip_bad, hold_bytes):
    """``(draw, pos_weight, skipped)`` of the objective: ``draw()`` gives one step's
    ``(windows, labels, caption rows)`` or None, ``skipped()`` the unreadable clips' ids."""
    if config.objective in ("causal", "oracle"):
        oracle = config.objective == "oracle"
        windows = CausalWindows(
            scorer, manifest, records, train_idx, config.horizon_s, skip_bad, oracle
        )
        return (lambda: windows.draw(rng, config.batch_clips)), None, lambda: sorted(windows.bad)
    k = scorer.config.num_frames
    horizon = config.horizon_s if config.objective == "anticipate" else None
    clips = _HeldClips(scorer, manifest, records, train_idx, skip_bad, hold_bytes, horizon)
    labels = torch.tensor([1.0 if records[i].label == "collision" else 0.0 for i in train_idx])

    def draw():
        batch, picked = _draw_batch(clips, rng, len(train_idx), config.batch_clips, k)
        if not picked:
            return None
        pj = torch.as_tensor(np.repeat(np.asarray(picked), 2))  # (2b,)
        return torch.stack(batch), labels[pj], pj

    def skipped():
        return sorted(records[train_idx[j]].clip_id for j in clips.bad)

    return draw, L.pos_weight_from_labels(labels), skipped


def train_backbone(
    scorer,
    manifest: LoadedManifest,
    train_idx: np.ndarray,
    records: list,
    captions: torch.Tensor,
    config: BackboneTrainConfig,
    seed: int,
    progress: bool = True,
    skip_bad: bool = False,
    hold_bytes: int = 1 << 30,
) -> dict[str, Any]:
    """Train the video encoder end to end (with a temporary adapter + detector), then freeze it.

    Each step takes ``batch_clips`` training clips and, from each, two windows: the clip window
    (K frames over the whole clip, with the clip label) and one snippet (K consecutive frames) —
    for a collision clip with a known ``collision_frame`` a snippet that contains it, otherwise a
    random one — labelled with the clip label (objective ``"causal"``: ``batch_clips``
    anticipation-positive and as many negative causal windows of the training episodes). Loss: uncertainty-weighted BCE + in-batch cosine
    alignment of the adapted embedding to the frozen caption embedding.

    Clips are decoded when first drawn and kept in memory (resized to the model input) up to
    ``hold_bytes``; beyond that they are decoded again each time they are drawn (``"causal"``
    decodes every training episode once, up front, and holds them all).

    Returns:
        ``{"steps", "seconds", "final_loss", "skipped"}``.
    """
    info = {"steps": 0, "seconds": 0.0, "final_loss": float("nan")}
    if config.steps == 0:
        return info
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    draw, pos_weight, skipped = _batch_source(
        scorer, manifest, records, train_idx, config, rng, skip_bad, hold_bytes
    )
    caps = captions[torch.as_tensor(train_idx)]
    ids: dict[str, int] = {}
    cap_ids = torch.tensor([ids.setdefault(records[i].caption, len(ids)) for i in train_idx])

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        scorer.set_backbone_trainable(True)
        scorer.train()
        weighting = L.UncertaintyWeighting()
        opt = _optimizer(scorer, weighting, config)
        bar = None
        if progress:
            bar = tqdm(total=config.steps, desc="training backbone", unit="step", leave=False)
        loss_value = float("nan")
        try:
            for step in range(config.steps):
                drawn = draw()
                if drawn is None:
                    continue
                x, y, pj = drawn  # (2b, K, S, S, 3) uint8, (2b,) labels, (2b,) caption rows
                adapted, logit = scorer.head(scorer.encode_pixels(scorer.pixel_values(x)))
                cls = L.weighted_bce(logit, y, pos_weight)
                sim = L.cosine_embedding_loss(adapted, caps[pj], caption_ids=cap_ids[pj])
                loss = weighting(sim=sim, cls=cls)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loss_value = float(loss.detach())
                info["steps"] = step + 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss_value:.3f}")
        finally:
            if bar is not None:
                bar.close()
            scorer.set_backbone_trainable(False)
            scorer.eval()
    info["seconds"] = time.perf_counter() - start
    info["final_loss"] = loss_value
    info["skipped"] = skipped()
    return info
