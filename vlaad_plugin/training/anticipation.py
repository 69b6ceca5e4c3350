"""The anticipation objective: a causal window is positive iff a collision follows within H.

The paper's two objectives detect: a positive snippet contains the collision frame. A token is
read before a collision, never after it (a closed-loop episode ends at contact), so this module
adds a third objective beside them, on the same frozen backbone and heads:

- each causal window (K frames, scored at its last frame ``e``, exactly as RiskToken scores it)
  is labelled by the lead ``c - e`` to the collision frame ``c``: positive iff
  ``0 < c - e <= H * fps``; earlier windows of a collision clip and every window of a normal
  clip are negatives; windows at or after the impact are left out (``after_impact="ignore"``,
  the default) or counted positive (``"positive"``);
- ``anticipation``: every window is its own sample (BCE);
- ``anticipation_mil``: the windows within the horizon of one collision form a bag, LSE-pooled
  as in VLAAD-MIL (at least one of them must fire, not all), negatives stay single windows;
- with text, the adapted embedding of positive windows (bags) is aligned to the collision's
  caption and normal windows to theirs (the MIL-consistent cosine loss); early windows of a
  collision clip are not aligned (their caption describes what has not happened yet).

The trained head is an ordinary `VLAADScorer` head: `RiskToken.from_pretrained` runs it as is.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from vlaad_plugin.strict import StrictConfig, check_bool, check_choice, check_optional_float
from vlaad_plugin.training import losses as L
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.heads import ANTICIPATION_VARIANTS, HeadResult, head_state, make_head
from vlaad_plugin.windows import snippet_starts

__all__ = [
    "ANTICIPATION_VARIANTS",
    "AFTER_IMPACT",
    "AnticipationConfig",
    "WindowSet",
    "WindowBags",
    "window_labels",
    "default_horizon_s",
    "windows_from_cache",
    "anticipation_bags",
    "train_anticipation",
    "train_anticipation_variants",
    "window_logits",
]

AFTER_IMPACT = ("ignore", "positive")
DEFAULT_HORIZON_S = 2.0


@dataclass(frozen=True)
class AnticipationConfig(StrictConfig):
    """The anticipation labels.

    Attributes:
        horizon_s: H, seconds; None: from the data (`default_horizon_s`).
        after_impact: windows ending at or after the collision frame: ``"ignore"`` (left out:
            the token never runs there in closed loop) or ``"positive"``.
        text: align adapted window embeddings to captions (uncertainty-weighted with the BCE).
    """

    horizon_s: float | None = None
    after_impact: str = "ignore"
    text: bool = True

    def __post_init__(self) -> None:
        check_optional_float(self, "horizon_s", minimum=0.0, inclusive=False)
        check_choice(self, "after_impact", AFTER_IMPACT)
        check_bool(self, "text")


def window_labels(
    end_frames: np.ndarray,
    collision_frame: int | None,
    fps: float,
    horizon_s: float,
    after_impact: str = "ignore",
) -> tuple[np.ndarray, np.ndarray]:
    """Anticipation labels of windows that end at ``end_frames`` (frame or tick indices).

    Args:
        end_frames: ``(W,)`` index of each window's last frame.
        collision_frame: the collision's index on the same clock, None for a collision-free
            stream.
        fps: frames (ticks) per second of that clock.
        horizon_s: H.
        after_impact: ``"ignore"``: windows with ``e >= c`` are not valid; ``"positive"``: they
            are valid positives.

    Returns:
        ``(labels (W,) int8, valid (W,) bool)``; ``labels`` is 0 where not valid.
    """
    if after_impact not in AFTER_IMPACT:
        raise ValueError(f"after_impact: expected one of {AFTER_IMPACT}, got {after_impact!r}")
    e = np.asarray(end_frames, dtype=np.int64).reshape(-1)
    if collision_frame is None:
        return np.zeros(e.size, np.int8), np.ones(e.size, bool)
    lead = int(collision_frame) - e  # frames until the collision
    within = (lead > 0) & (lead <= horizon_s * fps + 1e-9)
    if after_impact == "ignore":
        valid = lead > 0
        labels = within
    else:
        valid = np.ones(e.size, bool)
        labels = within | (lead <= 0)
    return labels.astype(np.int8), valid


def default_horizon_s(
    collision_frames: Sequence[int], fps: float, preferred_s: float = DEFAULT_HORIZON_S
) -> float:
    """H from the data: ``preferred_s``, capped at half the median pre-impact history.

    A horizon as long as the clips' history would make every pre-impact window positive and
    leave no negatives before a collision; the result is a whole number of frames (>= 1).
    """
    history = np.asarray([c for c in collision_frames if c is not None], dtype=np.float64)
    if history.size == 0:
        return float(preferred_s)
    cap = 0.5 * float(np.median(history)) / fps
    frames = max(1, math.floor(min(preferred_s, cap) * fps + 1e-9))
    return frames / fps


# --------------------------------------------------------------------------------- windows


@dataclass
class WindowSet:
    """Embedded causal windows of several streams (clips or episodes).

    Attributes:
        embeds: ``(W, P)`` frozen video embeddings of the windows.
        stream: ``(W,)`` stream index of each window.
        end_frame: ``(W,)`` index of the window's last frame in its stream.
        collision_frame: per stream, the collision frame (None: collision-free).
        fps: per stream, frames per second.
        captions: ``(S, Dt)`` caption embedding per stream, or None.
        caption_ids: ``(S,)`` equal ids = same caption.
    """

    embeds: torch.Tensor
    stream: np.ndarray
    end_frame: np.ndarray
    collision_frame: list
    fps: list
    captions: torch.Tensor | None
    caption_ids: torch.Tensor

    @classmethod
    def from_lists(cls, embeds, stream, ends, collision, fps, captions, caption_ids) -> WindowSet:
        """Concatenate per-stream pieces: ``(W_i, P)`` embeddings, stream ids and end frames."""
        return cls(
            embeds=torch.cat(embeds),
            stream=np.concatenate(stream),
            end_frame=np.concatenate(ends),
            collision_frame=list(collision),
            fps=list(fps),
            captions=captions,
            caption_ids=caption_ids,
        )

    def labels(self, horizon_s: float, after_impact: str = "ignore"):
        """``(labels (W,), valid (W,))`` for every window (see `window_labels`)."""
        labels = np.zeros(self.stream.size, np.int8)
        valid = np.zeros(self.stream.size, bool)
        for s in np.unique(self.stream):
            at = np.flatnonzero(self.stream == s)
            lab, ok = window_labels(
                self.end_frame[at], self.collision_frame[s], self.fps[s], horizon_s, after_impact
            )
            labels[at], valid[at] = lab, ok
        return labels, valid


def windows_from_cache(data, idx: np.ndarray, num_frames: int, stride: int) -> WindowSet:
    """The snippets of clips ``idx`` of a `heads.HeadData` as windows (snippet = causal window).

    A snippet ``[s, s + K)`` is the window RiskToken scores when frame ``s + K - 1`` arrives.
    Clips shorter than K were left-padded by the cache: their frame indices shift by the padding.
    """
    cache = data.cache
    embeds, stream, ends = [], [], []
    collision, fps = [], []
    for j, i in enumerate(np.asarray(idx, dtype=np.int64)):
        rec = data.records[i]
        length = int(cache.num_frames[i])
        pad = max(0, num_frames - rec.num_frames) if rec.num_frames else 0
        starts = snippet_starts(length, num_frames, stride)
        embeds.append(cache.bag(int(i)))
        stream.append(np.full(starts.size, j))
        ends.append(starts + num_frames - 1 - pad)
        cf = rec.collision_frame if rec.label == "collision" else None
        collision.append(cf)
        fps.append(float(rec.fps or 4.0))
    sel = torch.as_tensor(np.asarray(idx, dtype=np.int64))
    captions = None if data.captions is None else data.captions[sel]
    return WindowSet.from_lists(
        embeds, stream, ends, collision, fps, captions, data.caption_ids[sel]
    )


@dataclass
class WindowBags:
    """Training samples of the anticipation objective: bags of windows.

    Attributes:
        bags: ``(B, T, P)`` window embeddings (zero padding).
        mask: ``(B, T)`` valid windows.
        labels: ``(B,)`` float 0/1.
        stream: ``(B,)`` the stream each bag comes from (its caption).
        aligned: ``(B,)`` bool: the bag takes part in the caption alignment.
    """

    bags: torch.Tensor
    mask: torch.Tensor
    labels: torch.Tensor
    stream: torch.Tensor
    aligned: torch.Tensor


def anticipation_bags(
    windows: WindowSet, horizon_s: float, *, mil: bool, after_impact: str = "ignore"
) -> WindowBags:
    """Bags for `train_anticipation`: a bag per positive window (or, with ``mil``, per
    collision stream: its positive windows), and a single-window bag per negative window."""
    labels, valid = windows.labels(horizon_s, after_impact)
    members: list[np.ndarray] = []
    bag_labels, bag_stream, aligned = [], [], []
    for w in np.flatnonzero(valid & (labels == 0)):
        s = int(windows.stream[w])
        members.append(np.array([w]))
        bag_labels.append(0.0)
        bag_stream.append(s)
        aligned.append(windows.collision_frame[s] is None)  # early collision windows: no caption
    positive = np.flatnonzero(valid & (labels == 1))
    groups = (
        [positive[windows.stream[positive] == s] for s in np.unique(windows.stream[positive])]
        if mil
        else [np.array([w]) for w in positive]
    )
    for g in groups:
        members.append(g)
        bag_labels.append(1.0)
        bag_stream.append(int(windows.stream[g[0]]))
        aligned.append(True)
    if not members:
        raise ValueError("no valid windows to train on (are all clips shorter than one window?)")
    t_max = max(m.size for m in members)
    p = windows.embeds.shape[1]
    bags = torch.zeros(len(members), t_max, p, dtype=windows.embeds.dtype)
    mask = torch.zeros(len(members), t_max, dtype=torch.bool)
    for b, m in enumerate(members):
        bags[b, : m.size] = windows.embeds[torch.as_tensor(m)]
        mask[b, : m.size] = True
    return WindowBags(
        bags,
        mask,
        torch.tensor(bag_labels),
        torch.tensor(bag_stream, dtype=torch.int64),
        torch.tensor(aligned, dtype=torch.bool),
    )


# --------------------------------------------------------------------------------- training


def window_logits(head, embeds: torch.Tensor, batch: int = 4096) -> np.ndarray:
    """Detector logits ``(W,)`` of a head for window embeddings ``(W, P)``."""
    out = []
    with torch.no_grad():
        for s in range(0, embeds.shape[0], batch):
            out.append(head.head(embeds[s : s + batch])[1])
    return torch.cat(out).double().numpy() if out else np.zeros(0)


def _step_loss(head, wb: WindowBags, b, windows, weighting, pos_weight, gamma, detach):
    """The loss of bags ``b``: BCE on the LSE-pooled bag logits (+ caption alignment)."""
    bags, mask, y = wb.bags[b], wb.mask[b], wb.labels[b]
    adapted, logits = head.head(bags)  # (b, T, D), (b, T)
    cls = L.weighted_bce(L.lse_pool(logits, gamma, mask), y, pos_weight)
    if weighting is None:
        return cls
    keep = wb.aligned[b]
    if int(keep.sum()) < 2:  # nothing to contrast in this batch
        return weighting(sim=cls.new_zeros(()), cls=cls)
    streams = wb.stream[b][keep]
    sim = L.mil_cosine_loss(
        adapted[keep],
        windows.captions[streams],
        logits[keep],
        y[keep],
        gamma,
        mask[keep],
        detach_attention=detach,
        caption_ids=windows.caption_ids[streams],
    )
    return weighting(sim=sim, cls=cls)


def train_anticipation(
    scorer,
    train: WindowSet,
    val: WindowSet,
    variant: str,
    seed: int,
    config,
    anticipation: AnticipationConfig,
    horizon_s: float,
    bar=None,
):
    """Train one anticipation head on embedded windows; threshold: Youden's J on ``val``.

    Args:
        scorer: the scorer whose frozen backbone embedded the windows.
        train, val: windows of the training and validation streams.
        variant: a key of `ANTICIPATION_VARIANTS`.
        config: a `heads.TrainConfig` (epochs, batch, lr, weight decay).
        horizon_s: H (resolved; see `default_horizon_s`).

    Returns:
        A `heads.HeadResult` (``mil=True``: clip scores pool the snippets).
    """
    if variant not in ANTICIPATION_VARIANTS:
        raise ValueError(f"variant: expected one of {list(ANTICIPATION_VARIANTS)}, got {variant!r}")
    mil, use_text, use_adapter = ANTICIPATION_VARIANTS[variant]
    use_text = use_text and anticipation.text and train.captions is not None
    start = time.perf_counter()
    wb = anticipation_bags(train, horizon_s, mil=mil, after_impact=anticipation.after_impact)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        head = make_head(scorer, use_adapter, seed)
        head.train()
        weighting = L.UncertaintyWeighting() if use_text else None
        params = [p for n, p in head.named_parameters() if n.startswith(("adapter.", "detector."))]
        groups = [{"params": params, "weight_decay": config.weight_decay}]
        if weighting is not None:
            groups.append({"params": list(weighting.parameters()), "weight_decay": 0.0})
        opt = torch.optim.Adam(groups, lr=config.lr)
        pos_weight = L.pos_weight_from_labels(wb.labels)
        gamma = head.config.mil_gamma
        gen = torch.Generator().manual_seed(seed)
        history: list[float] = []
        n = wb.labels.numel()
        for _ in range(config.epochs):
            order = torch.randperm(n, generator=gen)
            total, count = 0.0, 0
            for s in range(0, n, config.batch_size):
                b = order[s : s + config.batch_size]
                loss = _step_loss(
                    head, wb, b, train, weighting, pos_weight, gamma, config.detach_attention
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * b.numel()
                count += b.numel()
            history.append(total / max(count, 1))
            if bar is not None:
                bar.update(1)
        head.eval()
        labels, valid = val.labels(horizon_s, anticipation.after_impact)
        probs = M.sigmoid(window_logits(head, val.embeds))
        y = labels[valid]
        threshold = float(M.youden_threshold(y, probs[valid])[0]) if 0 < y.sum() < y.size else 0.5
    return HeadResult(
        variant=variant,
        seed=seed,
        mil=True,
        use_adapter=use_adapter,
        threshold=threshold,
        state=head_state(head),
        losses=history,
        loss_weights=weighting.weights() if weighting is not None else {},
        seconds=time.perf_counter() - start,
    )


def train_anticipation_variants(
    scorer,
    data,
    splits: dict[str, np.ndarray],
    variants: Sequence[str],
    seeds: Sequence[int],
    config,
    anticipation: AnticipationConfig,
    horizon_s: float,
    bar=None,
) -> list[HeadResult]:
    """`train_anticipation` for every variant x seed on a run's cached snippets.

    The windows are the clip cache's snippets (`windows_from_cache`): the same embeddings the
    paper's variants train on, so the anticipation rows cost no extra backbone call.

    Args:
        data: the run's `heads.HeadData`.
        splits: its ``train`` / ``val`` clip indices (`heads.split_indices`).
    """
    k, stride = scorer.config.num_frames, scorer.config.snippet_stride
    train = windows_from_cache(data, splits["train"], k, stride)
    val = windows_from_cache(data, splits["val"], k, stride)
    return [
        train_anticipation(scorer, train, val, v, s, config, anticipation, horizon_s, bar)
        for v in variants
        for s in seeds
    ]
