"""Training VLAAD and VLAAD-MIL heads on cached embeddings, the ablations, and evaluation.

```python
from vlaad_plugin.training import train_scorer, evaluate_run
run_dir = train_scorer("runs/quick/manifest.jsonl", "runs/scorer", mil=True, epochs=50, seed=0)
metrics = evaluate_run(run_dir, "runs/quick/manifest.jsonl")     # dict: auc, f1, accuracy, ...
```

Variants (the rows of the paper's Tables 2-3):

- ``zero_shot``: cosine between the frozen clip embedding and the prompt "a car accident is
  happening" (needs a text tower in the video embedding space, i.e. an X-CLIP checkpoint).
- ``no_text``: MIL heads trained with BCE only (no cosine loss).
- ``no_adapter``: MIL detector trained on the frozen embeddings (BCE only; nothing to align).
- ``no_mil``: clip-level heads (one embedding per clip), BCE + cosine.
- ``full``: MIL heads, BCE on the LSE-pooled bag logit + MIL-consistent cosine loss, weighted by
  homoscedastic uncertainty.

Without a backbone checkpoint the offline default backbone (`ScorerConfig.embedded()`) is first
trained end to end on the training split (:func:`train_backbone`), then frozen.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaad_plugin.training import losses as L
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.cache import (
    CachedEmbeddings,
    LoadedManifest,
    caption_cache,
    clip_window_indices,
    embedding_cache,
    load_manifest,
    pad_to_window,
)

__all__ = [
    "VARIANTS",
    "ZERO_SHOT_PROMPT",
    "TrainConfig",
    "BackboneTrainConfig",
    "HeadResult",
    "train_heads",
    "train_backbone",
    "train_scorer",
    "evaluate_run",
    "export_variant",
]

ZERO_SHOT_PROMPT = "a car accident is happening"
# name -> (mil, use_text, use_adapter); zero_shot is handled apart.
VARIANTS: dict[str, tuple[bool, bool, bool]] = {
    "no_text": (True, False, True),
    "no_adapter": (True, False, False),
    "no_mil": (False, True, True),
    "full": (True, True, True),
}
ALL_VARIANTS = ("zero_shot", *VARIANTS)
ROW_NAMES = {
    "zero_shot": "X-CLIP zero-shot",
    "no_text": "VLAAD (w/o Text)",
    "no_adapter": "VLAAD (w/o Adapter)",
    "no_mil": "VLAAD (w/o MIL)",
    "full": "**VLAAD (Full Model, MIL)**",
}


def _check_int(name: str, value: Any, lo: int, hi: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi and value > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{name} must be an int {rng}, got {value!r}")


def _check_float(name: str, value: Any, lo: float, hi: float, *, open_lo: bool = False) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > lo if open_lo else value >= lo) and value <= hi
    if not ok:
        rng = f"{'(' if open_lo else '['}{lo}, {hi}]"
        raise ValueError(f"{name} must be a float in {rng}, got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Head training hyperparameters (defaults: the paper's appendix).

    Attributes:
        epochs: passes over the training split (paper: 50).
        batch_size: training batch (paper: 256).
        eval_batch_size: evaluation batch (paper: 64).
        lr: Adam learning rate (paper: 1e-3).
        weight_decay: Adam weight decay (paper: 1e-4).
        val_fraction: share of the training split held out for validation when the manifest has
            no ``val`` clips (paper: 80/20).
        detach_attention: treat the LSE attention as a constant in the MIL cosine loss.
    """

    epochs: int = 50
    batch_size: int = 256
    eval_batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    detach_attention: bool = True

    def __post_init__(self) -> None:
        _check_int("epochs", self.epochs, 1, 100_000)
        _check_int("batch_size", self.batch_size, 1)
        _check_int("eval_batch_size", self.eval_batch_size, 1)
        _check_float("lr", self.lr, 0.0, 10.0, open_lo=True)
        _check_float("weight_decay", self.weight_decay, 0.0, 1.0)
        _check_float("val_fraction", self.val_fraction, 0.0, 0.9, open_lo=True)


@dataclass(frozen=True)
class BackboneTrainConfig:
    """Budget of the offline default backbone's training (the paper's simulated-data setting).

    Attributes:
        steps: optimiser steps (the budget knob: ~0.1 s per window forward+backward on 2 cores).
        batch_clips: clips per step; each gives two windows (the clip window and one snippet).
        lr: Adam learning rate of the video encoder (heads use 10x).
        weight_decay: Adam weight decay.
    """

    steps: int = 150
    batch_clips: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-4

    def __post_init__(self) -> None:
        _check_int("backbone steps", self.steps, 0, 1_000_000)
        _check_int("backbone batch_clips", self.batch_clips, 1)
        _check_float("backbone lr", self.lr, 0.0, 1.0, open_lo=True)
        _check_float("backbone weight_decay", self.weight_decay, 0.0, 1.0)


# ------------------------------------------------------------------------------------- data


@dataclass
class _Data:
    """Everything head training needs, aligned with the cache's clips."""

    cache: CachedEmbeddings
    labels: torch.Tensor  # (N,) float 0/1
    captions: torch.Tensor | None  # (N, Dt) caption embeddings
    caption_ids: torch.Tensor  # (N,) int: equal ids = same caption (not in-batch negatives)
    records: list  # ClipRecord, aligned with cache.clip_ids
    bags: torch.Tensor  # (N, T_max, P)
    mask: torch.Tensor  # (N, T_max) bool


def _align(manifest: LoadedManifest, cache: CachedEmbeddings, captions: torch.Tensor | None):
    by_id = {r.clip_id: r for r in manifest.records}
    records = [by_id[c] for c in cache.clip_ids]
    labels = torch.tensor([1.0 if r.label == "collision" else 0.0 for r in records])
    ids: dict[str, int] = {}
    caption_ids = torch.tensor([ids.setdefault(r.caption, len(ids)) for r in records])
    bags, mask = cache.padded_bags()
    if captions is not None:
        present = set(cache.clip_ids)
        keep = [i for i, r in enumerate(manifest.records) if r.clip_id in present]
        captions = captions[torch.tensor(keep, dtype=torch.int64)]
    return _Data(cache, labels, captions, caption_ids, records, bags, mask)


def _splits(records: list, seed: int, val_fraction: float) -> dict[str, np.ndarray]:
    """Indices of train / val / test; val carved 80/20 (stratified) from train when absent."""
    split = np.array([r.split for r in records])
    labels = np.array([r.label == "collision" for r in records])
    train = np.nonzero(split == "train")[0]
    val = np.nonzero(split == "val")[0]
    test = np.nonzero(split == "test")[0]
    if train.size == 0:
        raise ValueError(
            "the manifest has no clips with split 'train'; training needs some "
            f"(splits found: {sorted(set(split.tolist()))})"
        )
    if val.size == 0:
        rng = np.random.default_rng(seed)
        picked = []
        for cls in (True, False):
            members = train[labels[train] == cls]
            n_val = int(round(val_fraction * members.size))
            n_val = min(max(n_val, 1), members.size - 1) if members.size >= 2 else 0
            picked.extend(rng.permutation(members)[:n_val].tolist())
        val = np.sort(np.asarray(picked, dtype=np.int64))
        train = np.setdiff1d(train, val)
    for name, idx in (("train", train), ("val", val)):
        n_pos = int(labels[idx].sum())
        if n_pos == 0 or n_pos == idx.size:
            raise ValueError(
                f"the {name} split needs both collision and normal clips; got {n_pos} collision "
                f"of {idx.size} (too few clips, or one class missing from the manifest?)"
            )
    return {"train": train, "val": val, "test": test}


# ------------------------------------------------------------------------------------- heads


def _make_head(scorer, use_adapter: bool, seed: int):
    """A scorer sharing ``scorer``'s frozen video encoder, with fresh heads."""
    from vlaad_plugin.scorer import VLAADScorer

    config = replace(scorer.config, use_adapter=use_adapter)
    return VLAADScorer(config, seed=seed, video_encoder=scorer.video_encoder)


def _head_state(head) -> dict[str, torch.Tensor]:
    return {
        k: v.detach().cpu().contiguous()
        for k, v in head.state_dict().items()
        if k.startswith(("adapter.", "detector."))
    }


@dataclass
class HeadResult:
    """One trained head: its weights, threshold and training curve."""

    variant: str
    seed: int
    mil: bool
    use_adapter: bool
    threshold: float
    state: dict[str, torch.Tensor]
    losses: list[float] = field(default_factory=list)
    loss_weights: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    prompt_embed: torch.Tensor | None = None  # zero-shot only


def _logits(head, data: _Data, idx: np.ndarray, mil: bool, batch: int):
    """Clip scores (bag logit or clip logit) and per-snippet logits for clips ``idx``."""
    scores, traces = [], []
    gamma = head.config.mil_gamma
    with torch.no_grad():
        for s in range(0, idx.size, batch):
            b = torch.as_tensor(idx[s : s + batch])
            bags, mask = data.bags[b], data.mask[b]
            snippet = head.head(bags)[1]  # (b, T)
            if mil:
                clip = L.lse_pool(snippet, gamma, mask)
            else:
                clip = head.head(data.cache.clip_embeds[b])[1]
            scores.append(clip)
            traces.extend(snippet[k][mask[k]].numpy() for k in range(b.numel()))
    return torch.cat(scores).numpy() if scores else np.zeros(0), traces


def _zero_shot_logits(prompt: torch.Tensor, data: _Data, idx: np.ndarray):
    """Cosine of the frozen clip (and snippet) embeddings with the prompt, as scores."""
    clip = L.cosine_matrix(data.cache.clip_embeds[idx], prompt[None])[:, 0]
    snip = L.cosine_matrix(data.bags[idx], prompt[None])[..., 0]  # (n, T)
    mask = data.mask[idx]
    return clip.numpy(), [snip[k][mask[k]].numpy() for k in range(idx.size)]


def _youden_probability(labels: np.ndarray, logits: np.ndarray) -> float:
    return float(M.youden_threshold(labels, M.sigmoid(logits))[0])


def _adam(groups: list[dict], lr: float) -> torch.optim.Adam:
    """Adam (the paper's optimiser); the fused kernel where torch has it (same update rule)."""
    try:
        return torch.optim.Adam(groups, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # e.g. a dtype/device without a fused kernel
        return torch.optim.Adam(groups, lr=lr)


def _batch_bags(data: _Data, lengths: torch.Tensor, b: torch.Tensor):
    """Bags ``b`` cut to their longest valid length: ``(b, T, P)`` and a ``(b, T)`` mask.

    The mask is None when every bag of the batch fills all ``T`` snippets (the usual case):
    pooling with ``mask=None`` is the same computation without the masking passes.
    """
    n = lengths[b]  # (b,)
    t_max = int(n.max())
    bags = data.bags[b, :t_max] if t_max < data.bags.shape[1] else data.bags[b]
    if bool((n == t_max).all()):
        return bags, None
    return bags, data.mask[b, :t_max]


def train_heads(
    scorer,
    data: _Data,
    splits: dict[str, np.ndarray],
    variant: str,
    seed: int,
    config: TrainConfig,
    bar=None,
    *,
    parallel=None,
) -> HeadResult:
    """Train one variant's heads on cached embeddings; pick its threshold on validation.

    Args:
        parallel: for data-parallel training (`vlaad_plugin.distributed.ddp.train_heads_ddp`):
            ``parallel(head, weighting) -> (forward, after_backward)``, called once the head is
            built. ``forward(x)`` replaces ``head.head(x)`` on each batch's inputs and
            ``after_backward()`` runs between ``backward`` and the optimiser step. None: one
            process.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {list(VARIANTS)}, got {variant!r}")
    mil, use_text, use_adapter = VARIANTS[variant]
    if use_text and data.captions is None:
        raise ValueError(f"variant {variant!r} needs caption embeddings (use_text)")
    start = time.perf_counter()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        head = _make_head(scorer, use_adapter, seed)
        head.train()
        weighting = L.UncertaintyWeighting() if use_text else None
        forward, after_backward = (
            (head.head, None) if parallel is None else parallel(head, weighting)
        )
        params = [p for n, p in head.named_parameters() if n.startswith(("adapter.", "detector."))]
        groups = [{"params": params, "weight_decay": config.weight_decay}]
        if weighting is not None:
            groups.append({"params": list(weighting.parameters()), "weight_decay": 0.0})
        opt = _adam(groups, config.lr)
        train = torch.as_tensor(splits["train"])
        labels = data.labels
        pos_weight = L.pos_weight_from_labels(labels[train])
        gamma = head.config.mil_gamma
        gen = torch.Generator().manual_seed(seed)
        history: list[float] = []
        lengths = data.mask.sum(-1) if mil else None  # (N,) valid snippets per bag, once
        for _ in range(config.epochs):
            order = train[torch.randperm(train.numel(), generator=gen)]
            total = torch.zeros((), dtype=torch.float64)  # float64 running sum, as before
            count = 0
            for s in range(0, order.numel(), config.batch_size):
                b = order[s : s + config.batch_size]
                y = labels[b]
                if mil:
                    bags, mask = _batch_bags(data, lengths, b)  # (b, T, P), (b, T) or None
                    adapted, snippet = forward(bags)  # (b, T, D), (b, T)
                    logit = L.lse_pool(snippet, gamma, mask)  # (b,)
                else:
                    adapted, logit = forward(data.cache.clip_embeds[b])  # (b, D), (b,)
                cls = L.weighted_bce(logit, y, pos_weight)
                if weighting is not None:
                    cap = data.captions[b]
                    ids = data.caption_ids[b]
                    if mil:
                        sim = L.mil_cosine_loss(
                            adapted,
                            cap,
                            snippet,
                            y,
                            gamma,
                            mask,
                            detach_attention=config.detach_attention,
                            caption_ids=ids,
                        )
                    else:
                        sim = L.cosine_embedding_loss(adapted, cap, caption_ids=ids)
                    loss = weighting(sim=sim, cls=cls)
                else:
                    loss = cls
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if after_backward is not None:
                    after_backward()
                opt.step()
                total += loss.detach().double() * b.numel()
                count += b.numel()
            history.append(float(total) / max(count, 1))
            if bar is not None:
                bar.update(1)
        head.eval()
        val = splits["val"]
        val_logits, _ = _logits(head, data, val, mil, config.eval_batch_size)
        threshold = _youden_probability(data.labels[val].numpy().astype(int), val_logits)
    return HeadResult(
        variant=variant,
        seed=seed,
        mil=mil,
        use_adapter=use_adapter,
        threshold=threshold,
        state=_head_state(head),
        losses=history,
        loss_weights=weighting.weights() if weighting is not None else {},
        seconds=time.perf_counter() - start,
    )


def _zero_shot(prompt: torch.Tensor, data: _Data, splits: dict[str, np.ndarray]) -> HeadResult:
    val = splits["val"]
    scores, _ = _zero_shot_logits(prompt, data, val)
    thr = float(M.youden_threshold(data.labels[val].numpy().astype(int), scores)[0])
    return HeadResult("zero_shot", 0, False, False, thr, {}, prompt_embed=prompt.clone())


# ------------------------------------------------------------------------------- backbone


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
    random one — labelled with the clip label. Loss: uncertainty-weighted BCE + in-batch cosine
    alignment of the adapted embedding to the frozen caption embedding.

    Clips are decoded when first drawn and kept in memory (resized to the model input) up to
    ``hold_bytes``; beyond that they are decoded again each time they are drawn.

    Returns:
        ``{"steps", "seconds", "final_loss", "skipped"}``.
    """
    from vlaad_plugin.data import load_clip
    from vlaad_plugin.windows import snippet_starts

    info = {"steps": 0, "seconds": 0.0, "final_loss": float("nan")}
    if config.steps == 0:
        return info
    start = time.perf_counter()
    k = scorer.config.num_frames
    stride = scorer.config.snippet_stride
    size = scorer.config.image_size
    rng = np.random.default_rng(seed)
    held: dict[int, tuple[torch.Tensor, np.ndarray]] = {}  # clip -> (frames at S x S, starts)
    held_bytes = 0
    bad: set[int] = set()

    def clip_windows(j: int) -> tuple[torch.Tensor, np.ndarray] | None:
        """Frames (resized once to the model's input, uint8) and snippet starts of clip j."""
        nonlocal held_bytes
        if j in held:
            return held[j]
        rec = records[train_idx[j]]
        try:
            frames = pad_to_window(load_clip(rec, manifest.root), k)
        except (ValueError, OSError) as err:
            line = manifest.lines.get(rec.clip_id)
            msg = f"{manifest.path}: manifest line {line} (clip {rec.clip_id!r}, frames {rec.frames!r}): {err}"
            if not skip_bad:
                raise ValueError(msg + " (pass --skip-bad to skip unreadable clips)") from None
            bad.add(j)
            return None
        t = torch.from_numpy(np.ascontiguousarray(frames))
        if t.shape[1:3] != (size, size):  # the preprocessor then only normalises
            x = scorer.preprocess(t)  # (L, 3, S, S) normalised
            x = (x - scorer.preprocess.shift) / scorer.preprocess.scale
            t = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()
        starts = snippet_starts(len(frames), k, stride)
        cf = rec.collision_frame
        if rec.label == "collision" and cf is not None:
            covering = starts[(starts <= cf) & (starts + k > cf)]
            starts = covering if covering.size else starts
        if held_bytes + t.numel() <= hold_bytes:  # keep in memory up to the budget
            held[j] = (t, starts)
            held_bytes += t.numel()
        return t, starts

    labels = torch.tensor([1.0 if records[i].label == "collision" else 0.0 for i in train_idx])
    caps = captions[torch.as_tensor(train_idx)]
    ids: dict[str, int] = {}
    cap_ids = torch.tensor([ids.setdefault(records[i].caption, len(ids)) for i in train_idx])
    pos_weight = L.pos_weight_from_labels(labels)

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        scorer.set_backbone_trainable(True)
        scorer.train()
        weighting = L.UncertaintyWeighting()
        opt = torch.optim.Adam(
            [
                {"params": list(scorer.video_encoder.parameters()), "lr": config.lr},
                {
                    "params": list(scorer.adapter.parameters())
                    + list(scorer.detector.parameters()),
                    "lr": config.lr * 10,
                },
                {"params": list(weighting.parameters()), "lr": config.lr * 10, "weight_decay": 0.0},
            ],
            weight_decay=config.weight_decay,
        )
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=config.steps, desc="training backbone", unit="step", leave=False)
        n = len(train_idx)
        loss_value = float("nan")
        try:
            for step in range(config.steps):
                pool = np.setdiff1d(np.arange(n), np.fromiter(bad, dtype=np.int64, count=len(bad)))
                if pool.size == 0:
                    raise ValueError(f"{manifest.path}: no readable training clips")
                batch, picked = [], []
                for j in rng.permutation(pool)[: 2 * config.batch_clips]:
                    got = clip_windows(int(j))
                    if got is None:
                        continue
                    frames, starts = got
                    batch.append(frames[torch.as_tensor(clip_window_indices(len(frames), k))])
                    s = int(rng.choice(starts))
                    batch.append(frames[s : s + k])
                    picked.append(int(j))
                    if len(picked) == config.batch_clips:
                        break
                if not picked:
                    continue
                pick = np.asarray(picked)
                x = torch.stack(batch)  # (2b, K, S, S, 3)
                pj = torch.as_tensor(np.repeat(pick, 2))
                adapted, logit = scorer.head(scorer.encode_pixels(scorer.pixel_values(x)))
                y = labels[pj]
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
    info["skipped"] = sorted(records[train_idx[j]].clip_id for j in bad)
    return info


# ------------------------------------------------------------------------------- evaluation


def _evaluate_heads(
    scorer, results: list[HeadResult], data: _Data, idx: np.ndarray, batch: int
) -> dict[str, Any]:
    """Per variant: per-seed AUC/F1/accuracy at the stored threshold, localisation, ROC/traces."""
    y = data.labels[idx].numpy().astype(int)
    k = scorer.config.num_frames
    stride = scorer.config.snippet_stride
    out: dict[str, Any] = {}
    for res in results:
        if res.variant == "zero_shot":
            scores, traces = _zero_shot_logits(res.prompt_embed, data, idx)
            probs, trace_probs = scores, traces  # cosine in [-1, 1]; threshold on the same scale
        else:
            head = _make_head(scorer, res.use_adapter, res.seed)
            head.load_state_dict({**head.state_dict(), **res.state})
            head.eval()
            scores, traces = _logits(head, data, idx, res.mil, batch)
            probs = M.sigmoid(scores)
            trace_probs = [M.sigmoid(t) for t in traces]
        entry = {"seed": res.seed, "threshold": res.threshold}
        if 0 < y.sum() < y.size:
            entry["auc"] = M.roc_auc(y, probs)
        else:
            entry["auc"] = float("nan")
        entry.update(M.binary_metrics(y, probs, res.threshold))
        loc = M.localisation_metrics(
            trace_probs,
            y.tolist(),
            [data.records[i].collision_frame for i in idx],
            [data.records[i].fps or 4.0 for i in idx],
            res.threshold,
            k,
            stride,
        )
        entry["localisation"] = loc.to_dict()
        bucket = out.setdefault(res.variant, {"per_seed": [], "_probs": [], "_traces": []})
        bucket["per_seed"].append(entry)
        bucket["_probs"].append(probs)
        bucket["_traces"].append(trace_probs)
    for bucket in out.values():
        seeds = bucket["per_seed"]
        for key in ("auc", "f1", "accuracy", "balanced_accuracy", "threshold"):
            mean, std = M.mean_std([s[key] for s in seeds])
            bucket[key] = {"mean": mean, "std": std}
        for key in seeds[0]["localisation"]:
            mean, std = M.mean_std([s["localisation"][key] for s in seeds])
            bucket.setdefault("localisation", {})[key] = {"mean": mean, "std": std}
    return out


def _fmt(stat: dict[str, float] | None) -> str:
    if stat is None or stat["mean"] is None or math.isnan(stat["mean"]):
        return "n/a"
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}"


def _table(variants: dict[str, Any], n_eval: int, split: str, n_seeds: int, note: str) -> str:
    lines = [
        f"Evaluation on split `{split}` ({n_eval} clips), mean ± std over {n_seeds} seed(s); "
        "F1 and accuracy at the validation-chosen threshold (Youden's J).",
        "",
        "| Model | AUC (↑) | F1 (↑) | Acc. (↑) |",
        "|---|---|---|---|",
    ]
    for name in ALL_VARIANTS:
        v = variants.get(name)
        row = ROW_NAMES[name]
        if v is None:
            lines.append(f"| {row} | n/a | n/a | n/a |")
        else:
            lines.append(f"| {row} | {_fmt(v['auc'])} | {_fmt(v['f1'])} | {_fmt(v['accuracy'])} |")
    lines += [
        "",
        "Temporal localisation (clips with a collision frame; snippet time = its last frame):",
        "",
        "| Model | peak within ±1 s (↑) | warned before impact (↑) | lead time s | "
        "false-alarm rate on normal snippets (↓) |",
        "|---|---|---|---|---|",
    ]
    for name in ("no_mil", "full"):
        v = variants.get(name)
        if v is None:
            continue
        loc = v["localisation"]
        lines.append(
            f"| {ROW_NAMES[name]} | {_fmt(loc['peak_within_tol'])} | {_fmt(loc['warned_share'])} "
            f"| {_fmt(loc['lead_time_mean_s'])} | {_fmt(loc['false_alarm_rate'])} |"
        )
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(obj):
    """NaN -> None, drop private keys, for strict JSON."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _write_outputs(
    run_dir: Path,
    scorer,
    results: list[HeadResult],
    data: _Data,
    idx: np.ndarray,
    split: str,
    batch: int,
    main_variant: str,
    note: str,
    extra: dict[str, Any],
    plots: bool,
) -> dict[str, Any]:
    variants = _evaluate_heads(scorer, results, data, idx, batch)
    main = variants[main_variant]
    metrics = {
        "auc": main["auc"]["mean"],
        "f1": main["f1"]["mean"],
        "accuracy": main["accuracy"]["mean"],
        "threshold": float(scorer.threshold),
        "variant": main_variant,
        "split": split,
        "n_clips": int(idx.size),
        "n_collision": int(data.labels[idx].sum()),
        "seeds": sorted({r.seed for r in results if r.variant != "zero_shot"}),
        "variants": variants,
        **extra,
    }
    n_seeds = len(metrics["seeds"])
    _atomic_text(
        run_dir / "metrics.json", json.dumps(_clean(metrics), indent=2, default=_json_default)
    )
    _atomic_text(run_dir / "table.md", _table(variants, int(idx.size), split, n_seeds, note))
    if plots:
        from vlaad_plugin.training import plots as P

        P.write_all(
            run_dir / "plots",
            variants,
            data,
            idx,
            scorer.config.num_frames,
            scorer.config.snippet_stride,
        )
    return metrics


# ------------------------------------------------------------------------------- heads on disk


def _save_head(run_dir: Path, res: HeadResult) -> None:
    from safetensors.torch import save

    tensors = dict(res.state)
    if res.prompt_embed is not None:
        tensors["prompt_embed"] = res.prompt_embed
    meta = {
        "variant": res.variant,
        "seed": str(res.seed),
        "mil": str(res.mil),
        "use_adapter": str(res.use_adapter),
        "threshold": repr(res.threshold),
    }
    path = run_dir / "heads" / f"{res.variant}_seed{res.seed}.safetensors"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(save({k: v.contiguous() for k, v in tensors.items()}, metadata=meta))
    os.replace(tmp, path)


def _load_heads(run_dir: Path) -> list[HeadResult]:
    from safetensors.torch import load_file, safe_open

    out = []
    for path in sorted((run_dir / "heads").glob("*.safetensors")):
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
        state = load_file(str(path))
        prompt = state.pop("prompt_embed", None)
        try:
            out.append(
                HeadResult(
                    variant=meta["variant"],
                    seed=int(meta["seed"]),
                    mil=meta["mil"] == "True",
                    use_adapter=meta["use_adapter"] == "True",
                    threshold=float(meta["threshold"]),
                    state=state,
                    prompt_embed=prompt,
                )
            )
        except (KeyError, ValueError) as err:
            raise ValueError(f"{path}: not a head file written by `vlaad train` ({err})") from None
    if not out:
        raise ValueError(
            f"{run_dir}: no heads/*.safetensors; is this a `vlaad train` run directory?"
        )
    return out


# ------------------------------------------------------------------------------- entry points


def _versions() -> dict[str, str]:
    import transformers

    from vlaad_plugin import __version__

    return {
        "vlaad_plugin": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def _text_encoder(config, backbone_dir: Path | None):
    """(encoder id, encode fn) for the scorer's caption space."""
    if config.text_encoder == "minilm":
        from vlaad_plugin.backbone import MiniLMTextEncoder

        holder: dict[str, Any] = {}

        def encode(texts: list[str]) -> torch.Tensor:
            if "enc" not in holder:
                holder["enc"] = MiniLMTextEncoder()
            return holder["enc"].encode(texts)

        return "minilm-all-MiniLM-L6-v2", encode
    if backbone_dir is None or not (backbone_dir / "config.json").is_file():
        return None, None
    raw = json.loads((backbone_dir / "config.json").read_text())
    if raw.get("model_type") != "xclip":
        return None, None
    from vlaad_plugin.backbone import XCLIPTextEncoder

    holder = {}

    def encode_x(texts: list[str]) -> torch.Tensor:
        if "enc" not in holder:
            holder["enc"] = XCLIPTextEncoder.from_pretrained(backbone_dir)
        return holder["enc"].encode(texts)

    return f"xclip-text:{backbone_dir.resolve()}", encode_x


def _build_scorer(backbone: str | os.PathLike | None, config, seed: int):
    """(scorer, backbone dir or None, needs backbone training)."""
    from vlaad_plugin.config import ScorerConfig
    from vlaad_plugin.scorer import VLAADScorer

    if backbone is None:
        cfg = config or ScorerConfig.embedded()
        return VLAADScorer(cfg, seed=seed), None, True
    path = Path(backbone)
    if not (path / "config.json").is_file():
        raise ValueError(
            f"--backbone {path}: expected a local X-CLIP checkpoint or a VLAAD scorer directory "
            "(a folder with config.json)"
        )
    raw = json.loads((path / "config.json").read_text())
    if raw.get("model_type") == "xclip":
        overrides = {} if config is None else {"text_encoder": config.text_encoder}
        return VLAADScorer.from_xclip(path, seed=seed, **overrides), path, False
    if raw.get("format") == "vlaad-scorer":
        scorer = VLAADScorer.from_pretrained(path)
        src = scorer.provenance.get("backbone")
        return scorer, Path(src) if src else None, False
    raise ValueError(
        f"--backbone {path}: config.json is neither an X-CLIP checkpoint (model_type 'xclip') "
        f"nor a VLAAD scorer (format 'vlaad-scorer'); got keys {sorted(raw)[:8]}"
    )


def _save_final_scorer(
    run_dir: Path,
    scorer,
    results,
    main_variant: str,
    seed: int,
    manifest,
    cache,
    tcfg,
    *,
    backbone: str | None,
    backbone_trained: bool,
    **extra_provenance: Any,
):
    """The run's scorer (the main variant's heads at `seed`) with its provenance, saved at
    `run_dir`, plus every trained head under `run_dir/heads`. Returns the scorer."""
    main = next(r for r in results if r.variant == main_variant and r.seed == seed)
    final = _make_head(scorer, main.use_adapter, seed)
    final.load_state_dict({**final.state_dict(), **main.state})
    final.threshold = main.threshold
    final.provenance = {
        "manifest": str(Path(manifest).resolve()),
        "manifest_hash": cache.path.name,
        "variant": main_variant,
        "mil": main.mil,
        "seed": seed,
        "epochs": tcfg.epochs,
        "backbone": backbone,
        "backbone_trained": backbone_trained,
        **extra_provenance,
    }
    final.save_pretrained(run_dir)
    for res in results:
        _save_head(run_dir, res)
    return final


def train_scorer(
    manifest: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    mil: bool = True,
    backbone: str | os.PathLike | None = None,
    train_backbone_too: bool = False,
    epochs: int = 50,
    seed: int = 0,
    n_seeds: int = 5,
    variants: tuple[str, ...] = ALL_VARIANTS,
    scorer_config=None,
    train_config: TrainConfig | None = None,
    backbone_config: BackboneTrainConfig | None = None,
    cache_dir: str | os.PathLike | None = None,
    skip_bad: bool = False,
    plots: bool = True,
    progress: bool = True,
    export_counterpart: bool = True,
) -> Path:
    """Train VLAAD / VLAAD-MIL (+ ablations over ``n_seeds`` seeds) and write a run directory.

    Args:
        manifest: the clip manifest (JSONL).
        out_dir: the run directory; `VLAADScorer.from_pretrained(out_dir)` loads the main scorer
            (``full`` with ``mil=True``, ``no_mil`` otherwise; first seed).
        mil: which variant becomes the main scorer.
        backbone: a local X-CLIP checkpoint or VLAAD scorer directory, used frozen; None trains
            the offline default backbone (``scorer_config`` or `ScorerConfig.embedded()`) first.
        train_backbone_too: also train a given ``backbone`` (it is frozen otherwise).
        epochs: head-training epochs (overrides ``train_config.epochs``).
        seed: first seed (backbone training, split and the first head seed).
        n_seeds: head seeds ``seed, seed + 1, ...``.
        variants: which of ``zero_shot, no_text, no_adapter, no_mil, full`` to train.
        scorer_config: architecture for the default backbone (tests pass `ScorerConfig.tiny(...)`).
        train_config: head hyperparameters (paper defaults).
        backbone_config: backbone-training budget.
        cache_dir: embedding cache folder (default: ``.vlaad-cache`` beside the manifest).
        skip_bad: skip unreadable clips instead of failing.
        plots: write PNG plots.
        progress: show tqdm bars.
        export_counterpart: also write the other main model as a scorer directory:
            ``out_dir/no_mil`` (clip-level VLAAD) when ``mil``, else ``out_dir/full``.

    Returns:
        The run directory.
    """
    t0 = time.perf_counter()
    _check_int("n_seeds", n_seeds, 1, 100)
    unknown = sorted(set(variants) - set(ALL_VARIANTS))
    if unknown or not variants:
        raise ValueError(f"unknown variants {unknown}; valid: {list(ALL_VARIANTS)}")
    main_variant = "full" if mil else "no_mil"
    variants = tuple(v for v in ALL_VARIANTS if v in set(variants) | {main_variant})
    tcfg = replace(train_config or TrainConfig(), epochs=epochs)
    bcfg = backbone_config or BackboneTrainConfig()
    run_dir = Path(out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    man = load_manifest(manifest, skip_bad=skip_bad)
    cache_dir = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"

    scorer, backbone_dir, needs_training = _build_scorer(backbone, scorer_config, seed)
    needs_training = needs_training or train_backbone_too
    enc_id, encode = _text_encoder(scorer.config, backbone_dir)
    if encode is None and any(VARIANTS[v][1] for v in variants if v in VARIANTS):
        raise ValueError(
            f"no text encoder for text_encoder={scorer.config.text_encoder!r}: variants with text "
            "need MiniLM (text_encoder='minilm') or an X-CLIP checkpoint with its tokenizer"
        )
    captions_all = (
        caption_cache([r.caption for r in man.records], enc_id, encode, cache_dir)
        if encode
        else None
    )
    backbone_info: dict[str, Any] = {"trained": False}
    if needs_training:
        if captions_all is None:
            raise ValueError("backbone training needs caption embeddings (a text encoder)")
        pre_splits = _splits(man.records, seed, tcfg.val_fraction)
        backbone_info = train_backbone(
            scorer,
            man,
            pre_splits["train"],
            man.records,
            captions_all,
            bcfg,
            seed,
            progress,
            skip_bad=skip_bad,
        )
        backbone_info["trained"] = True
        scorer.save_pretrained(run_dir / "backbone")

    cache = embedding_cache(scorer, man, cache_dir, skip_bad=skip_bad, progress=progress)
    data = _align(man, cache, captions_all)
    splits = _splits(data.records, seed, tcfg.val_fraction)
    seeds = list(range(seed, seed + n_seeds))

    results: list[HeadResult] = []
    note = ""
    if "zero_shot" in variants:
        if (
            enc_id is not None
            and scorer.config.text_dim == scorer.config.video_dim
            and (scorer.config.text_encoder == "xclip")
        ):
            prompt = caption_cache([ZERO_SHOT_PROMPT], enc_id, encode, cache_dir)[0]
            results.append(_zero_shot(prompt, data, splits))
        else:
            note = (
                "X-CLIP zero-shot: n/a — the backbone has no text tower in its video embedding "
                "space (offline default / MiniLM captions); pass --backbone with an X-CLIP "
                "checkpoint for this row."
            )
    trained = [v for v in variants if v in VARIANTS]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(trained) * n_seeds * tcfg.epochs, desc="training heads", unit="epoch")
    try:
        for v in trained:
            for s in seeds:
                results.append(train_heads(scorer, data, splits, v, s, tcfg, bar))
    finally:
        if bar is not None:
            bar.close()

    final = _save_final_scorer(
        run_dir, scorer, results, main_variant, seed, manifest, cache, tcfg,
        backbone=str(backbone_dir.resolve()) if backbone_dir else None,
        backbone_trained=bool(backbone_info.get("trained")),
    )  # fmt: skip
    counterpart = "no_mil" if mil else "full"
    if export_counterpart and counterpart in variants:
        export_variant(run_dir, counterpart, run_dir / counterpart, seed)

    eval_split = "test" if splits["test"].size else "val"
    idx = splits[eval_split]
    head_seconds = [r.seconds for r in results if r.variant in VARIANTS]
    run_info = {
        "argv": sys.argv,
        "manifest": str(Path(manifest).resolve()),
        "cache": {
            "path": str(cache.path),
            "hit": cache.hit,
            "backbone_calls": cache.backbone_calls,
        },
        "skipped_clips": cache.skipped,
        "skipped_manifest_lines": man.skipped_lines,
        "splits": {k: int(v.size) for k, v in splits.items()},
        "seeds": seeds,
        "variants": list(variants),
        "main_variant": main_variant,
        "scorer_config": scorer.config.to_dict(),
        "train_config": asdict(tcfg),
        "backbone_config": asdict(bcfg),
        "backbone": backbone_info,
        "text_encoder": enc_id,
        "versions": _versions(),
        "timings_s": {
            "total": time.perf_counter() - t0,
            "head_training_total": float(sum(head_seconds)),
            "head_training_mean_per_run": float(np.mean(head_seconds)) if head_seconds else 0.0,
        },
        "training_curves": {f"{r.variant}_seed{r.seed}": r.losses for r in results if r.losses},
        "loss_weights": {
            f"{r.variant}_seed{r.seed}": r.loss_weights for r in results if r.loss_weights
        },
    }
    if cache.skipped:
        warnings.warn(f"skipped {len(cache.skipped)} unreadable clip(s)", stacklevel=2)
    _write_outputs(
        run_dir,
        final,
        results,
        data,
        idx,
        eval_split,
        tcfg.eval_batch_size,
        main_variant,
        note,
        {"skipped": len(cache.skipped) + len(man.skipped_lines)},
        plots,
    )
    run_info["timings_s"]["total"] = time.perf_counter() - t0
    _atomic_text(
        run_dir / "run.json", json.dumps(_clean(run_info), indent=2, default=_json_default)
    )
    return run_dir


def export_variant(
    run_dir: str | os.PathLike,
    variant: str,
    out_dir: str | os.PathLike | None = None,
    seed: int | None = None,
) -> Path:
    """Write one trained head of a run as a standalone scorer directory.

    E.g. ``export_variant(run, "no_mil")`` gives the clip-level VLAAD scorer of a run whose main
    scorer is VLAAD-MIL (same frozen backbone), loadable with `VLAADScorer.from_pretrained` and
    `RiskToken.from_pretrained`.

    Args:
        run_dir: written by :func:`train_scorer`.
        variant: ``full``, ``no_mil``, ``no_text`` or ``no_adapter``.
        out_dir: destination (default ``run_dir / variant``).
        seed: which seed's head (default: the run's first seed).

    Returns:
        The scorer directory.
    """
    from vlaad_plugin.scorer import VLAADScorer

    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {list(VARIANTS)}, got {variant!r}")
    run_dir = Path(run_dir)
    root = VLAADScorer.from_pretrained(run_dir)
    heads = [r for r in _load_heads(run_dir) if r.variant == variant]
    if not heads:
        raise ValueError(f"{run_dir}: no {variant!r} heads (trained variants: see heads/)")
    seed = min(r.seed for r in heads) if seed is None else seed
    match = [r for r in heads if r.seed == seed]
    if not match:
        raise ValueError(
            f"{run_dir}: no {variant!r} head for seed {seed}; seeds: {sorted(r.seed for r in heads)}"
        )
    res = match[0]
    scorer = _make_head(root, res.use_adapter, seed)
    scorer.load_state_dict({**scorer.state_dict(), **res.state})
    scorer.threshold = res.threshold
    scorer.provenance = {**root.provenance, "variant": variant, "mil": res.mil, "seed": seed}
    out = Path(out_dir) if out_dir is not None else run_dir / variant
    scorer.save_pretrained(out)
    return out


def evaluate_run(
    run_dir: str | os.PathLike,
    manifest: str | os.PathLike,
    *,
    split: str = "held-out",
    cache_dir: str | os.PathLike | None = None,
    skip_bad: bool = False,
    plots: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate every head of a run directory on a manifest; rewrite its metrics, table, plots.

    Args:
        run_dir: written by :func:`train_scorer`.
        manifest: clips to evaluate (the training manifest, or another domain's).
        split: ``held-out`` (``test`` clips, or ``val`` when there are none), ``train``, ``val``,
            ``test`` or ``all``.
        cache_dir: embedding cache folder (default: beside the manifest).
        skip_bad: skip unreadable clips.
        plots: write PNG plots.
        progress: tqdm bars.

    Returns:
        The metrics dict written to ``run_dir/metrics.json``.
    """
    from vlaad_plugin.scorer import VLAADScorer

    valid = ("held-out", "train", "val", "test", "all")
    if split not in valid:
        raise ValueError(f"split must be one of {valid}, got {split!r}")
    run_dir = Path(run_dir)
    scorer = VLAADScorer.from_pretrained(run_dir)
    results = _load_heads(run_dir)
    man = load_manifest(manifest, skip_bad=skip_bad)
    cache_dir = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"
    cache = embedding_cache(scorer, man, cache_dir, skip_bad=skip_bad, progress=progress)
    data = _align(man, cache, None)
    names = np.array([r.split for r in data.records])
    if split == "held-out":
        chosen = "test" if (names == "test").any() else "val"
        idx = np.nonzero(names == chosen)[0]
    elif split == "all":
        chosen, idx = "all", np.arange(len(data.records))
    else:
        chosen, idx = split, np.nonzero(names == split)[0]
    if idx.size == 0:
        raise ValueError(
            f"{man.path}: no clips in split {chosen!r} (splits present: "
            f"{sorted(set(names.tolist()))}); pass --split all to evaluate every clip"
        )
    main_variant = scorer.provenance.get("variant", "full")
    note = ""
    if not any(r.variant == "zero_shot" for r in results):
        note = "X-CLIP zero-shot: n/a (not trained in this run; needs an X-CLIP text tower)."
    return _write_outputs(
        run_dir,
        scorer,
        results,
        data,
        idx,
        chosen,
        64,
        main_variant,
        note,
        {
            "manifest": str(Path(manifest).resolve()),
            "skipped": len(cache.skipped) + len(man.skipped_lines),
            "cache_hit": cache.hit,
        },
        plots,
    )
