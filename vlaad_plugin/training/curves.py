"""Learning curves of the offline default backbone: validation AUC vs backbone steps and vs the
share of the training clips, so a budget is chosen from a measured curve, not guessed.

```
python -m vlaad_plugin.training.curves --manifest runs/medium/manifest.jsonl --out runs/curve \
    --steps 0,50,100,150,300 [--fractions 0.25,0.5,1] [--variant full] [--threads 1]
```

Steps: one backbone is trained in segments up to each checkpoint (a fresh Adam state per segment,
so a point is close to, not identical with, a run of that budget), then frozen, embedded and given
fresh heads (one seed) whose clip-level validation AUC is the point. Fractions: a backbone is
trained from scratch on a stratified, seeded share of the training clips at the largest step
budget. Writes ``curve.json`` (points, commands, timings) and ``curve.png``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaad_plugin._io import atomic_write, atomic_write_json
from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.backbone_training import BackboneTrainConfig, train_backbone
from vlaad_plugin.training.cache import caption_cache, embedding_cache, load_manifest
from vlaad_plugin.training.heads import (
    TrainConfig,
    align_data,
    head_logits,
    make_head,
    split_indices,
    train_heads,
)
from vlaad_plugin.training.trainer import text_encoder

__all__ = ["subsample", "backbone_curve", "main"]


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


def _point(scorer, man, captions, splits, variant, seed, tcfg, cache_dir) -> dict[str, Any]:
    """Freeze, embed, train one head; its validation AUC and threshold."""
    cache = embedding_cache(scorer, man, cache_dir, progress=False)
    data = align_data(man, cache, captions)
    res = train_heads(scorer, data, splits, variant, seed, tcfg)
    head = make_head(scorer, res.use_adapter, seed)
    head.load_state_dict({**head.state_dict(), **res.state})
    head.eval()
    val = splits["val"]
    scores, _ = head_logits(head, data, val, res.mil, tcfg.eval_batch_size)
    y = data.labels[val].numpy().astype(int)
    return {"val_auc": M.roc_auc(y, scores), "threshold": res.threshold, "n_val": int(val.size)}


def backbone_curve(
    manifest: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    steps: Sequence[int] = (0, 50, 100, 150),
    fractions: Sequence[float] = (),
    variant: str = "full",
    seed: int = 0,
    scorer_config: ScorerConfig | None = None,
    backbone_config: BackboneTrainConfig | None = None,
    train_config: TrainConfig | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Measure validation AUC vs backbone steps (and vs training-set share); write the curve."""
    out_dir = Path(out_dir)
    man = load_manifest(manifest)
    cache_dir = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"
    cfg = scorer_config or ScorerConfig.embedded()
    bcfg = backbone_config or BackboneTrainConfig()
    tcfg = train_config or TrainConfig()
    enc_id, encode = text_encoder(cfg, None)
    if encode is None:
        raise ValueError("the backbone curve needs a caption space (text_encoder='minilm')")
    captions = caption_cache([r.caption for r in man.records], enc_id, encode, cache_dir)
    splits = split_indices(man.records, seed, tcfg.val_fraction)
    doc: dict[str, Any] = {"manifest": str(Path(manifest).resolve()), "variant": variant,
                           "seed": seed, "argv": sys.argv, "steps": [], "fractions": []}  # fmt: skip
    scorer, done = VLAADScorer(cfg, seed=seed), 0
    for target in sorted(set(int(s) for s in steps)):
        t0 = time.perf_counter()
        if target > done:
            train_backbone(scorer, man, splits["train"], man.records, captions,
                           bcfg.replace(steps=target - done), seed + done, progress=False)  # fmt: skip
        done = target
        doc["steps"].append({"steps": target, **_point(scorer, man, captions, splits, variant,
                             seed, tcfg, cache_dir), "seconds": time.perf_counter() - t0})  # fmt: skip
    budget = max(int(s) for s in steps) if steps else bcfg.steps
    for fraction in sorted(set(float(f) for f in fractions)):
        t0 = time.perf_counter()
        part = {**splits, "train": subsample(man.records, splits["train"], fraction, seed)}
        scorer = VLAADScorer(cfg, seed=seed)
        train_backbone(scorer, man, part["train"], man.records, captions,
                       bcfg.replace(steps=budget), seed, progress=False)  # fmt: skip
        point = _point(scorer, man, captions, part, variant, seed, tcfg, cache_dir)
        doc["fractions"].append({"fraction": fraction, "train_clips": int(part["train"].size),
                                 "steps": budget, **point,
                                 "seconds": time.perf_counter() - t0})  # fmt: skip
    atomic_write_json(out_dir / "curve.json", doc, indent=2)
    _plot(out_dir / "curve.png", doc)
    return doc


def _plot(path: Path, doc: dict[str, Any]) -> None:
    import matplotlib  # optional extra (plots), imported when a plot is drawn

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    panels = [k for k in ("steps", "fractions") if doc[k]]
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.0), squeeze=False)
    for ax, key in zip(axes[0], panels, strict=True):
        x = [p["steps" if key == "steps" else "train_clips"] for p in doc[key]]
        ax.plot(x, [p["val_auc"] for p in doc[key]], marker="o")
        ax.set_xlabel("backbone steps" if key == "steps" else "training clips")
        ax.set_ylabel(f"val AUC ({doc['variant']})")
        ax.set_ylim(0.0, 1.0)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m vlaad_plugin.training.curves``."""
    parser = argparse.ArgumentParser(prog="python -m vlaad_plugin.training.curves")
    parser.add_argument("--manifest", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--steps", default="0,50,100,150", help="comma-separated checkpoints")
    parser.add_argument("--fractions", default="", help="e.g. 0.25,0.5,1 (empty: none)")
    parser.add_argument("--variant", default="full")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=50, help="head epochs per point")
    parser.add_argument("--preset", choices=("embedded", "tiny"), default="embedded")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    doc = backbone_curve(
        args.manifest,
        args.out,
        steps=[int(s) for s in args.steps.split(",") if s.strip()],
        fractions=[float(f) for f in args.fractions.split(",") if f.strip()],
        variant=args.variant,
        seed=args.seed,
        scorer_config=ScorerConfig.tiny(text_encoder="minilm") if args.preset == "tiny" else None,
        train_config=TrainConfig(epochs=args.epochs),
    )
    for key in ("steps", "fractions"):
        for p in doc[key]:
            print(key, {k: round(v, 4) if isinstance(v, float) else v for k, v in p.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
