"""Head training on cached embeddings: the variants, their config, the loop, heads on disk.

Variants (the rows of the paper's Tables 2-3; ``zero_shot`` needs no training):

- ``zero_shot``: cosine between the frozen clip embedding and the prompt "a car accident is
  happening" (needs a text tower in the video embedding space, i.e. an X-CLIP checkpoint).
- ``no_text``: MIL heads trained with BCE only (no cosine loss).
- ``no_adapter``: MIL detector trained on the frozen embeddings (BCE only; nothing to align).
- ``no_mil``: clip-level heads (one embedding per clip), BCE + cosine.
- ``full``: MIL heads, BCE on the LSE-pooled bag logit + MIL-consistent cosine loss, weighted by
  homoscedastic uncertainty.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, safe_open, save

from vlaad_plugin._io import atomic_write_bytes
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.strict import StrictConfig, check_bool, check_float, check_int
from vlaad_plugin.training import losses as L
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.cache import CachedEmbeddings, LoadedManifest

__all__ = [
    "ALL_VARIANTS",
    "ANTICIPATION_VARIANTS",
    "PAPER_VARIANTS",
    "ROW_NAMES",
    "VARIANTS",
    "ZERO_SHOT_PROMPT",
    "HeadData",
    "HeadResult",
    "TrainConfig",
    "align_data",
    "head_logits",
    "head_state",
    "load_heads",
    "make_head",
    "save_head",
    "split_indices",
    "train_heads",
    "zero_shot_head",
    "zero_shot_logits",
]

ZERO_SHOT_PROMPT = "a car accident is happening"
# name -> (mil, use_text, use_adapter); zero_shot is handled apart.
VARIANTS: dict[str, tuple[bool, bool, bool]] = {
    "no_text": (True, False, True),
    "no_adapter": (True, False, False),
    "no_mil": (False, True, True),
    "full": (True, True, True),
}
# Beyond the paper: windows labelled by a collision within H after them
# (`vlaad_plugin.training.anticipation`, which trains them); same (mil, text, adapter) layout.
ANTICIPATION_VARIANTS: dict[str, tuple[bool, bool, bool]] = {
    "anticipation": (False, True, True),
    "anticipation_mil": (True, True, True),
}
PAPER_VARIANTS = ("zero_shot", *VARIANTS)
"""The rows of the paper's tables (what `train_scorer` trains by default)."""
ALL_VARIANTS = (*PAPER_VARIANTS, *ANTICIPATION_VARIANTS)
ROW_NAMES = {
    "zero_shot": "X-CLIP zero-shot",
    "no_text": "VLAAD (w/o Text)",
    "no_adapter": "VLAAD (w/o Adapter)",
    "no_mil": "VLAAD (w/o MIL)",
    "full": "**VLAAD (Full Model, MIL)**",
    "anticipation": "Anticipation (windows, H)",
    "anticipation_mil": "Anticipation-MIL (bags within H)",
    "oracle": "oracle risk (privileged reference, not a scorer)",
}


@dataclass(frozen=True)
class TrainConfig(StrictConfig):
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
        check_int(self, "epochs", minimum=1, maximum=100_000)
        check_int(self, "batch_size", minimum=1)
        check_int(self, "eval_batch_size", minimum=1)
        check_float(self, "lr", minimum=0.0, inclusive=False)
        check_float(self, "lr", maximum=10.0)
        check_float(self, "weight_decay", minimum=0.0, maximum=1.0)
        check_float(self, "val_fraction", minimum=0.0, inclusive=False)
        check_float(self, "val_fraction", maximum=0.9)
        check_bool(self, "detach_attention")


# ------------------------------------------------------------------------------------- data


@dataclass
class HeadData:
    """Everything head training needs, aligned with the cache's clips."""

    cache: CachedEmbeddings
    labels: torch.Tensor  # (N,) float 0/1
    captions: torch.Tensor | None  # (N, Dt) caption embeddings
    caption_ids: torch.Tensor  # (N,) int: equal ids = same caption (not in-batch negatives)
    records: list  # ClipRecord, aligned with cache.clip_ids
    bags: torch.Tensor  # (N, T_max, P)
    mask: torch.Tensor  # (N, T_max) bool


def align_data(
    manifest: LoadedManifest, cache: CachedEmbeddings, captions: torch.Tensor | None
) -> HeadData:
    """`HeadData` for the cache's clips (``captions``: one row per manifest record, or None)."""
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
    return HeadData(cache, labels, captions, caption_ids, records, bags, mask)


def split_indices(records: list, seed: int, val_fraction: float) -> dict[str, np.ndarray]:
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


def make_head(scorer, use_adapter: bool, seed: int):
    """A scorer sharing ``scorer``'s frozen video encoder, with fresh heads."""
    config = replace(scorer.config, use_adapter=use_adapter)
    return VLAADScorer(config, seed=seed, video_encoder=scorer.video_encoder)


def head_state(head) -> dict[str, torch.Tensor]:
    """The trainable head weights (adapter + detector) of a scorer, detached, on the CPU."""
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


def head_logits(head, data: HeadData, idx: np.ndarray, mil: bool, batch: int):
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


def zero_shot_logits(prompt: torch.Tensor, data: HeadData, idx: np.ndarray):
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


def _batch_bags(data: HeadData, lengths: torch.Tensor, b: torch.Tensor):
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


def _batch_loss(forward, weighting, data: HeadData, lengths, b, pos_weight, gamma, config):
    """One batch's loss: pos-weighted BCE on the clip (MIL: LSE-pooled bag) logit, plus the
    uncertainty-weighted (MIL-)cosine alignment when the variant uses text (``weighting``).

    ``lengths`` (valid snippets per bag) is given for MIL variants, None for clip-level ones.
    """
    y = data.labels[b]
    mil = lengths is not None
    if mil:
        bags, mask = _batch_bags(data, lengths, b)  # (b, T, P), (b, T) or None
        adapted, snippet = forward(bags)  # (b, T, D), (b, T)
        logit = L.lse_pool(snippet, gamma, mask)  # (b,)
    else:
        adapted, logit = forward(data.cache.clip_embeds[b])  # (b, D), (b,)
    cls = L.weighted_bce(logit, y, pos_weight)
    if weighting is None:
        return cls
    cap = data.captions[b]
    ids = data.caption_ids[b]
    if mil:
        sim = L.mil_cosine_loss(adapted, cap, snippet, y, gamma, mask,
                                detach_attention=config.detach_attention, caption_ids=ids)  # fmt: skip
    else:
        sim = L.cosine_embedding_loss(adapted, cap, caption_ids=ids)
    return weighting(sim=sim, cls=cls)


def train_heads(
    scorer,
    data: HeadData,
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
        parallel: for data-parallel training (`vlaad_plugin.distributed.ddp.head_parallel`):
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
        head = make_head(scorer, use_adapter, seed)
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
        pos_weight = L.pos_weight_from_labels(data.labels[train])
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
                loss = _batch_loss(forward, weighting, data, lengths, b, pos_weight, gamma, config)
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
        val_logits, _ = head_logits(head, data, val, mil, config.eval_batch_size)
        threshold = _youden_probability(data.labels[val].numpy().astype(int), val_logits)
    return HeadResult(
        variant=variant,
        seed=seed,
        mil=mil,
        use_adapter=use_adapter,
        threshold=threshold,
        state=head_state(head),
        losses=history,
        loss_weights=weighting.weights() if weighting is not None else {},
        seconds=time.perf_counter() - start,
    )


def zero_shot_head(
    prompt: torch.Tensor, data: HeadData, splits: dict[str, np.ndarray]
) -> HeadResult:
    """The zero-shot "head": the prompt embedding, its threshold picked on validation."""
    val = splits["val"]
    scores, _ = zero_shot_logits(prompt, data, val)
    thr = float(M.youden_threshold(data.labels[val].numpy().astype(int), scores)[0])
    return HeadResult("zero_shot", 0, False, False, thr, {}, prompt_embed=prompt.clone())


# ------------------------------------------------------------------------------- heads on disk


def save_head(run_dir: Path, res: HeadResult) -> None:
    """Write one head as ``run_dir/heads/<variant>_seed<seed>.safetensors`` (atomically)."""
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
    atomic_write_bytes(path, save({k: v.contiguous() for k, v in tensors.items()}, metadata=meta))


def load_heads(run_dir: Path) -> list[HeadResult]:
    """Every head `save_head` wrote under ``run_dir/heads``, in file-name order."""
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
