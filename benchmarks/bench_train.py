"""Head training on cached embeddings vs recomputing the embeddings, in one run.

    ./run python benchmarks/bench_train.py                  # 10k MIL bags, 50 epochs, 2 threads
    ./run python benchmarks/bench_train.py --bags 2000 --epochs 5 --threads 1   # quick look

The cached side is measured in full: `train_heads` (the trainer's own loop; variant ``full``:
LSE-pooled BCE + MIL cosine loss + uncertainty weighting) for ``--epochs`` epochs over ``--bags``
bags of ``--snippets`` snippet embeddings. The recompute side (the backbone run on every snippet
of every bag in every epoch, as a training loop without a cache would) is far too slow to run in
full on a CPU, so it is **extrapolated** from timing ``--probe-windows`` backbone windows; the
output says so. One-time cache construction (one backbone pass per window) is reported too.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training.cache import CachedEmbeddings
from vlaad_plugin.training.heads import HeadData, TrainConfig, train_heads


def _data(n_bags: int, snippets: int, video_dim: int, text_dim: int, seed: int) -> HeadData:
    g = torch.Generator().manual_seed(seed)
    labels = (torch.rand(n_bags, generator=g) < 0.3).float()  # (N,) ~30 % collisions
    bags = torch.randn(n_bags, snippets, video_dim, generator=g)  # (N, T, P)
    # a learnable signal: one snippet of each collision bag is shifted along a fixed direction
    direction = torch.randn(video_dim, generator=g)
    where = torch.randint(0, snippets, (n_bags,), generator=g)
    bags[torch.arange(n_bags), where] += 2.0 * labels[:, None] * direction
    caption_ids = torch.randint(0, 50, (n_bags,), generator=g) + 50 * labels.long()
    caption_table = torch.randn(100, text_dim, generator=g)
    offsets = torch.arange(n_bags + 1) * snippets
    cache = CachedEmbeddings(
        clip_ids=[f"b{i}" for i in range(n_bags)],
        clip_embeds=bags.mean(1),
        snippet_embeds=bags.reshape(-1, video_dim),
        snippet_offsets=offsets,
        num_frames=[40] * n_bags,
        skipped={},
        hit=True,
        path=None,
    )
    mask = torch.ones(n_bags, snippets, dtype=torch.bool)
    return HeadData(cache, labels, caption_table[caption_ids], caption_ids, [], bags, mask)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bags", type=int, default=10_000)
    parser.add_argument("--snippets", type=int, default=9, help="T (40 frames, K 8, stride 4: 9)")
    parser.add_argument("--epochs", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--preset", choices=("embedded", "tiny", "base"), default="embedded")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--probe-windows", type=int, default=64)
    parser.add_argument("--variant", default="full", choices=("full", "no_text", "no_mil"))
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = getattr(ScorerConfig, args.preset)()
    if args.preset == "tiny":
        cfg = ScorerConfig.tiny(text_encoder="minilm")
    scorer = VLAADScorer(cfg, seed=0)
    data = _data(args.bags, args.snippets, cfg.video_dim, cfg.text_dim, seed=0)
    n_train = int(0.8 * args.bags)
    perm = np.random.default_rng(0).permutation(args.bags)
    splits = {"train": perm[:n_train], "val": perm[n_train:], "test": perm[:0]}
    tcfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size)

    t0, c0 = time.perf_counter(), time.process_time()
    res = train_heads(scorer, data, splits, args.variant, 0, tcfg)
    cached_s = time.perf_counter() - t0
    cached_cpu_s = time.process_time() - c0

    # Recompute side: time the backbone on real-sized uint8 windows (preprocess + X-CLIP video).
    k, size = cfg.num_frames, cfg.image_size
    windows = torch.randint(0, 256, (args.probe_windows, k, size, size, 3), dtype=torch.uint8)
    scorer.embed_clips(windows[:2])  # warm-up
    t0 = time.perf_counter()
    for s in range(0, args.probe_windows, 16):
        scorer.embed_clips(windows[s : s + 16])
    per_window = (time.perf_counter() - t0) / args.probe_windows
    windows_per_epoch = n_train * (args.snippets if args.variant != "no_mil" else 1)
    recompute_s = per_window * windows_per_epoch * args.epochs + cached_s
    build_s = per_window * args.bags * (args.snippets + 1)
    out = {
        "preset": args.preset,
        "threads": args.threads,
        "bags": args.bags,
        "train_bags": n_train,
        "snippets_per_bag": args.snippets,
        "epochs": args.epochs,
        "variant": args.variant,
        "cached_train_s": round(cached_s, 2),
        "cached_train_cpu_s": round(cached_cpu_s, 2),
        "cached_s_per_epoch": round(cached_s / args.epochs, 3),
        "cached_cpu_s_per_epoch": round(cached_cpu_s / args.epochs, 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "backbone_s_per_window": round(per_window, 5),
        "recompute_train_s_extrapolated": round(recompute_s, 1),
        "speedup_cached_vs_recompute": round(recompute_s / cached_s, 1),
        "one_time_cache_build_s_extrapolated": round(build_s, 1),
        "final_train_loss": round(res.losses[-1], 4),
        "val_threshold": round(res.threshold, 4),
    }
    print(
        f"cached: {args.epochs} epochs on {n_train} train bags x {args.snippets} snippets "
        f"({args.variant}, {args.preset}, {args.threads} threads): {cached_s:.1f} s wall measured "
        f"({cached_cpu_s:.1f} CPU-s, {cached_s / args.epochs:.2f} s/epoch; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
    )
    print(
        f"recompute: {per_window * 1e3:.1f} ms per backbone window measured on "
        f"{args.probe_windows} windows; {windows_per_epoch} windows/epoch x {args.epochs} epochs "
        f"= {recompute_s:.0f} s EXTRAPOLATED (not run in full)"
    )
    print(f"ratio recompute / cached = {recompute_s / cached_s:.0f}x")
    print(
        f"one-time cache build (all {args.snippets + 1} windows of {args.bags} bags): "
        f"{build_s:.0f} s extrapolated"
    )
    print(json.dumps(out))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
