"""What can be read from a trained scorer's frozen embeddings, window by window?

Window AUC / AP on the train, val and test splits (every pre-impact frame of a stitched episode
is one causal window, positive iff a collision follows within ``--horizon-frames``) for:
the run's saved heads, a class-balanced logistic-regression probe fitted on the TRAIN windows of
the frozen embeddings, and the driving agent's identity alone (no pixels). The README's "Why,
measured" table comes from::

    ./run python benchmarks/probe_scorer_windows.py --manifest M RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import metrics
from vlaad_plugin.training.cache import load_manifest
from vlaad_plugin.training.episodes import embed_episodes, stitch_episodes
from vlaad_plugin.training.streaming import average_precision

__all__ = ["main", "window_labels"]

SPLITS = ("train", "val", "test")


def window_labels(episodes, offsets: np.ndarray, horizon_frames: int):
    """Per frame: label, pre-impact mask, split and episode index, each ``(N,)``."""
    n = int(offsets[-1])
    label, keep = np.zeros(n, np.int64), np.ones(n, bool)
    split, episode = np.empty(n, object), np.zeros(n, np.int64)
    for i, ep in enumerate(episodes):
        a, b = int(offsets[i]), int(offsets[i + 1])
        t = np.arange(b - a)
        split[a:b], episode[a:b] = ep.split, i
        if ep.collision_frame is not None:
            to_go = ep.collision_frame - t
            keep[a:b] = to_go > 0
            label[a:b] = (to_go > 0) & (to_go <= horizon_frames)
    return label, keep, split, episode


def _report(name: str, scores, label, keep, split) -> None:
    parts = []
    for s in SPLITS:
        mask = keep & (split == s)
        y, x = label[mask], scores[mask]
        if y.size and y.min() != y.max():
            parts.append(
                f"{s}: AUC {metrics.roc_auc(y, x):.3f} AP {average_precision(y, x):.3f} "
                f"(pos {int(y.sum())}/{y.size})"
            )
    print(f"{name:32s} " + " | ".join(parts), flush=True)


def main(argv: list[str] | None = None) -> None:
    """Print the three kinds of score per run and split."""
    # scikit-learn is pinned in requirements.lock (a dependency of the stack), not of the package.
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="vlaad train run directories")
    parser.add_argument("--manifest", required=True, type=Path, help="the runs' collection")
    parser.add_argument("--cache-dir", type=Path, default=None, help="embedding cache")
    parser.add_argument("--horizon-frames", type=int, default=8, help="2 s at 4 Hz (default)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    manifest = load_manifest(args.manifest)
    episodes = stitch_episodes(manifest.records)
    for run in args.runs:
        scorer = VLAADScorer.from_pretrained(run)
        emb = embed_episodes(scorer, manifest, episodes, args.cache_dir)
        label, keep, split, episode = window_labels(
            episodes, emb.offsets.numpy(), args.horizon_frames
        )
        for head_dir in (run, run / "no_mil"):
            if not (head_dir / "config.json").is_file():
                continue
            with torch.no_grad():
                logits = VLAADScorer.from_pretrained(head_dir).head(emb.embeds)[1]  # (N,)
            _report(f"{head_dir.name} head", logits.double().numpy(), label, keep, split)
        x = emb.embeds.numpy()  # (N, P)
        train = keep & (split == "train")
        scale = StandardScaler().fit(x[train])
        for c in (0.01, 0.1, 1.0):
            probe = LogisticRegression(C=c, class_weight="balanced", max_iter=2000)
            probe.fit(scale.transform(x[train]), label[train])
            _report(
                f"linear probe C={c}",
                probe.decision_function(scale.transform(x)),
                label,
                keep,
                split,
            )
        agent = np.array([float(episodes[i].agent == "degraded") for i in episode])
        _report("agent identity only", agent, label, keep, split)  # (ties count one half)


if __name__ == "__main__":
    main()
