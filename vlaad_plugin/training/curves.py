"""Learning curves of the offline default backbone: validation figures vs backbone steps and vs
the share of the training clips, so a budget (and a backbone objective) is chosen from a measured
curve, not guessed.

```
python -m vlaad_plugin.training.curves --manifest runs/medium/manifest.jsonl --out runs/curve \
    --steps 0,50,100,150,300 [--fractions 0.25,0.5,1] [--variant full] [--threads 1]
python -m vlaad_plugin.training.curves --manifest runs/medium/manifest.jsonl \
    --out runs/curve-causal --objective causal --backbone-batch 8 --steps 0,100,300
```

Steps: one backbone (objective ``--objective``, `backbone_training.BACKBONE_OBJECTIVES`) is
trained in segments up to each checkpoint (a fresh Adam state per segment, so a point is close
to, not identical with, a run of that budget), then frozen and embedded. Each point records two
things, each from fresh heads (one seed):

- ``val_auc``: clip-level validation AUC of a ``--variant`` head (the paper's measure);
- ``val_window_auc`` / ``val_window_ap``: what the token is about: an anticipation head
  (``--stream-variant``) run causally over every frame of the whole validation episodes
  (`streaming_eval.run_streaming`, thresholds and metrics both on ``val``), scored on the
  anticipation window labels (NaN where the validation episodes hold one class only).

The privileged oracle reference (`streaming_eval.ORACLE_ROW`, when the collection recorded
oracle risks) does not depend on the backbone: it is recorded once, under ``streaming.oracle``.
Fractions: a backbone is trained from scratch on a stratified, seeded share of the training
clips at the largest step budget. Writes ``curve.json`` (points, configs, commands, timings) and
``curve.png``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaad_plugin._io import atomic_write, atomic_write_json
from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.anticipation import AnticipationConfig, train_anticipation_variants
from vlaad_plugin.training.backbone_training import (
    BACKBONE_OBJECTIVES,
    BackboneTrainConfig,
    train_backbone,
)
from vlaad_plugin.training.cache import caption_cache, embedding_cache, load_manifest
from vlaad_plugin.training.heads import (
    ANTICIPATION_VARIANTS,
    VARIANTS,
    TrainConfig,
    align_data,
    head_logits,
    make_head,
    split_indices,
    train_heads,
)
from vlaad_plugin.training.streaming_eval import (
    ORACLE_ROW,
    StreamingConfig,
    resolve_horizon,
    run_streaming,
)
from vlaad_plugin.training.trainer import text_encoder

__all__ = ["subsample", "backbone_curve", "main"]

STREAM_FIGURES = ("window_auc", "window_ap")
"""The streaming figures of each point (`streaming.streaming_metrics` keys, ``val_`` prefixed)."""


def subsample(records: Sequence, idx: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """A stratified (collision / normal), seeded ``fraction`` of clips ``idx`` (>= 1 per class)."""
    idx = np.asarray(idx, dtype=np.int64)
    if fraction >= 1.0:
        return idx
    rng = np.random.default_rng(seed)
    keep = []
    for cls in ("collision", "normal"):
        members = idx[[records[i].label == cls for i in idx]]
        n = max(1, int(round(fraction * members.size))) if members.size else 0
        keep.append(rng.permutation(members)[:n])
    return np.sort(np.concatenate(keep))


@dataclass(frozen=True)
class _Stream:
    """How every point's streaming figures are measured (one value for the whole curve)."""

    variant: str
    anticipation: AnticipationConfig
    horizon_s: float
    config: StreamingConfig


def _point(scorer, man, captions, splits, variant, seed, tcfg, cache_dir, stream):
    """Freeze, embed, train a clip head and an anticipation head.

    Returns:
        ``(point, summary)``: the clip head's validation AUC and threshold plus the anticipation
        head's streaming figures on the validation episodes, and the streaming summary
        (`streaming_eval.streaming_evaluation`).
    """
    # both caches are keyed by the backbone hash: a point never reuses another's embeddings
    cache = embedding_cache(scorer, man, cache_dir, progress=False)
    data = align_data(man, cache, captions)
    res = train_heads(scorer, data, splits, variant, seed, tcfg)
    head = make_head(scorer, res.use_adapter, seed)
    head.load_state_dict({**head.state_dict(), **res.state})
    head.eval()
    val = splits["val"]
    scores, _ = head_logits(head, data, val, res.mil, tcfg.eval_batch_size)
    y = data.labels[val].numpy().astype(int)
    point = {"val_auc": M.roc_auc(y, scores), "threshold": res.threshold, "n_val": int(val.size)}
    ant = train_anticipation_variants(scorer, data, splits, [stream.variant], [seed], tcfg,
                                      stream.anticipation, stream.horizon_s)  # fmt: skip
    summary, _ = run_streaming(scorer, ant, man, cache_dir, stream.config)
    row = summary["variants"][stream.variant]["per_seed"][0]
    point.update({f"val_{k}": float(row["overall"][k]) for k in STREAM_FIGURES})
    point["val_stream_threshold"] = float(row["threshold"])
    return point, summary


def _streaming_record(stream: _Stream, summary: dict[str, Any]) -> dict[str, Any]:
    """curve.json's ``streaming``: the setup, the validation episodes and the oracle row."""
    oracle = summary["variants"].get(ORACLE_ROW)
    return {
        "variant": stream.variant,
        "anticipation": stream.anticipation.to_dict(),
        "config": summary["config"],
        "horizon_s": summary["horizon_s"],
        "episodes": summary["report_episodes"],
        "collision_events": summary["report_collision_events"],
        "note": summary["note"],
        ORACLE_ROW: None
        if oracle is None
        else {f"val_{k}": float(oracle["per_seed"][0]["overall"][k]) for k in STREAM_FIGURES},
    }


def _check_inputs(man, variant: str, stream_variant: str) -> None:
    """Clear errors before any backbone step is spent."""
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {list(VARIANTS)}, got {variant!r}")
    if stream_variant not in ANTICIPATION_VARIANTS:
        raise ValueError(
            f"stream_variant: expected one of {list(ANTICIPATION_VARIANTS)}, got {stream_variant!r}"
        )
    if not any(r.split == "val" for r in man.records):
        splits = sorted({r.split for r in man.records})
        raise ValueError(
            f"{man.path}: the streaming figures need whole validation episodes (clips with split "
            f"'val'); splits found: {splits}"
        )


def backbone_curve(
    manifest: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    steps: Sequence[int] = (0, 50, 100, 150),
    fractions: Sequence[float] = (),
    variant: str = "full",
    stream_variant: str = "anticipation",
    seed: int = 0,
    scorer_config: ScorerConfig | None = None,
    backbone_config: BackboneTrainConfig | None = None,
    train_config: TrainConfig | None = None,
    anticipation: AnticipationConfig | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Measure validation figures vs backbone steps (and vs training-set share); write the curve.

    Args:
        variant: the clip head of ``val_auc`` (`heads.VARIANTS`).
        stream_variant: the anticipation head of ``val_window_auc`` / ``val_window_ap``
            (`heads.ANTICIPATION_VARIANTS`).
        backbone_config: the backbone's objective, batch and horizon (``steps`` is set per
            point).
        anticipation: the anticipation labels; its horizon (None: from the data) is also the
            streaming evaluation's.

    Returns:
        The ``curve.json`` document.
    """
    out_dir = Path(out_dir)
    man = load_manifest(manifest)
    _check_inputs(man, variant, stream_variant)
    cache_dir = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"
    cfg = scorer_config or ScorerConfig.embedded()
    bcfg = backbone_config or BackboneTrainConfig()
    tcfg = train_config or TrainConfig()
    acfg = anticipation or AnticipationConfig()
    horizon = resolve_horizon(acfg.horizon_s, man.records)
    scfg = StreamingConfig(horizon_s=horizon, threshold_split="val", report_split="val")
    stream = _Stream(stream_variant, acfg, horizon, scfg)
    enc_id, encode = text_encoder(cfg, None)
    if encode is None:
        raise ValueError("the backbone curve needs a caption space (text_encoder='minilm')")
    captions = caption_cache([r.caption for r in man.records], enc_id, encode, cache_dir)
    splits = split_indices(man.records, seed, tcfg.val_fraction)
    doc: dict[str, Any] = {"manifest": str(Path(manifest).resolve()), "variant": variant,
                           "objective": bcfg.objective, "seed": seed, "argv": sys.argv,
                           "backbone_config": bcfg.to_dict(), "train_config": tcfg.to_dict(),
                           "streaming": None, "steps": [], "fractions": []}  # fmt: skip
    scorer, done = VLAADScorer(cfg, seed=seed), 0
    for target in sorted(set(int(s) for s in steps)):
        t0 = time.perf_counter()
        if target > done:
            train_backbone(scorer, man, splits["train"], man.records, captions,
                           bcfg.replace(steps=target - done), seed + done, progress=False)  # fmt: skip
        done = target
        point, summary = _point(scorer, man, captions, splits, variant, seed, tcfg, cache_dir,
                                stream)  # fmt: skip
        doc["streaming"] = doc["streaming"] or _streaming_record(stream, summary)
        doc["steps"].append({"steps": target, **point, "seconds": time.perf_counter() - t0})
        _write(out_dir, doc)  # after every point: a stopped curve keeps what it measured
    budget = max(int(s) for s in steps) if steps else bcfg.steps
    for fraction in sorted(set(float(f) for f in fractions)):
        t0 = time.perf_counter()
        part = {**splits, "train": subsample(man.records, splits["train"], fraction, seed)}
        scorer = VLAADScorer(cfg, seed=seed)
        train_backbone(scorer, man, part["train"], man.records, captions,
                       bcfg.replace(steps=budget), seed, progress=False)  # fmt: skip
        point, summary = _point(scorer, man, captions, part, variant, seed, tcfg, cache_dir,
                                stream)  # fmt: skip
        doc["streaming"] = doc["streaming"] or _streaming_record(stream, summary)
        doc["fractions"].append({"fraction": fraction, "train_clips": int(part["train"].size),
                                 "steps": budget, **point,
                                 "seconds": time.perf_counter() - t0})  # fmt: skip
        _write(out_dir, doc)
    _write(out_dir, doc)
    return doc


def _write(out_dir: Path, doc: dict[str, Any]) -> None:
    """``curve.json`` and ``curve.png`` of the points measured so far (atomic)."""
    atomic_write_json(out_dir / "curve.json", doc, indent=2)
    _plot(out_dir / "curve.png", doc)


_SERIES = (
    ("val_auc", "clip AUC ({variant})", "o", "-"),
    ("val_window_auc", "window AUC ({stream})", "s", "-"),
    ("val_window_ap", "window AP ({stream})", "^", "--"),
)
"""Each panel's lines: (point key, legend label, marker, line style)."""


def _plot(path: Path, doc: dict[str, Any]) -> None:
    import matplotlib  # optional extra (plots), imported when a plot is drawn

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    panels = [k for k in ("steps", "fractions") if doc[k]]
    if not panels:
        return
    stream = doc["streaming"] or {}
    names = {"variant": doc["variant"], "stream": stream.get("variant", "?")}
    oracle = stream.get(ORACLE_ROW)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.2), squeeze=False)
    for ax, key in zip(axes[0], panels, strict=True):
        x = [p["steps" if key == "steps" else "train_clips"] for p in doc[key]]
        for k, (field, label, marker, style) in enumerate(_SERIES):
            y = [p.get(field, math.nan) for p in doc[key]]
            ax.plot(x, y, marker=marker, ls=style, color=f"C{k}", label=label.format(**names),
                    clip_on=False)  # fmt: skip
        if oracle and math.isfinite(oracle["val_window_auc"]):
            ax.axhline(oracle["val_window_auc"], color="C1", ls=":", lw=1.0,
                       label="window AUC (oracle risk)")  # fmt: skip
        ax.set_xlabel("backbone steps" if key == "steps" else "training clips")
        ax.set_ylabel("validation")
        ax.set_title(f"objective: {doc.get('objective', '?')}", fontsize=9)
        ax.set_ylim(0.0, 1.0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m vlaad_plugin.training.curves")
    parser.add_argument("--manifest", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--steps", default="0,50,100,150", help="comma-separated checkpoints")
    parser.add_argument("--fractions", default="", help="e.g. 0.25,0.5,1 (empty: none)")
    parser.add_argument("--variant", default="full", help="the clip head of val_auc")
    parser.add_argument("--stream-variant", default="anticipation",
                        choices=tuple(ANTICIPATION_VARIANTS),
                        help="the anticipation head of val_window_auc / val_window_ap")  # fmt: skip
    parser.add_argument("--objective", choices=BACKBONE_OBJECTIVES, default="detect",
                        help="the backbone's training objective (BackboneTrainConfig.objective)")  # fmt: skip
    parser.add_argument("--backbone-batch", type=int, default=8, help="clips per backbone step")
    parser.add_argument("--horizon", type=float, default=None,
                        help="H, seconds, of the backbone's anticipate/causal objective, the "
                        "anticipation labels and the streaming windows (default: from the data; "
                        "the backbone's own default otherwise)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=50, help="head epochs per point")
    parser.add_argument("--preset", choices=("embedded", "tiny"), default="embedded")
    parser.add_argument("--threads", type=int, default=None)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m vlaad_plugin.training.curves``."""
    args = _parser().parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    horizon = {"horizon_s": args.horizon} if args.horizon else {}
    doc = backbone_curve(
        args.manifest,
        args.out,
        steps=[int(s) for s in args.steps.split(",") if s.strip()],
        fractions=[float(f) for f in args.fractions.split(",") if f.strip()],
        variant=args.variant,
        stream_variant=args.stream_variant,
        seed=args.seed,
        scorer_config=ScorerConfig.tiny(text_encoder="minilm") if args.preset == "tiny" else None,
        backbone_config=BackboneTrainConfig(
            objective=args.objective, batch_clips=args.backbone_batch, **horizon
        ),
        train_config=TrainConfig(epochs=args.epochs),
        anticipation=AnticipationConfig(horizon_s=args.horizon),
    )
    for key in ("steps", "fractions"):
        for p in doc[key]:
            print(key, {k: round(v, 4) if isinstance(v, float) else v for k, v in p.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
