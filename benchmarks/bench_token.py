"""RiskToken streaming cost: cached vs uncached, 20 Hz ticks with a 4 Hz frame (stride 5), CPU.

    ./run python benchmarks/bench_token.py [--configs tiny base] [--ticks 40] [--threads 2]

"uncached" is the paper's loop: every tick preprocesses all K frames and runs the backbone.
"cached" is RiskToken: each new frame is preprocessed once, the backbone runs only when a frame
arrives. Both run on the same frames, alternating tick by tick, so machine noise hits both alike.
Random weights (timing does not depend on them). Prints one table and the cached/uncached ratio.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer, __version__


def measure(tokens: dict[str, RiskToken], frames: np.ndarray) -> dict[str, float]:
    """Step every token on every tick, alternating tick by tick, so noise hits all alike."""
    seconds = dict.fromkeys(tokens, 0.0)
    for frame in frames:
        for mode, token in tokens.items():
            start = time.perf_counter()
            token.step(frame)
            seconds[mode] += time.perf_counter() - start
    return seconds


def bench(name: str, ticks: int, stride: int, repeats: int, streams: int) -> dict:
    config = getattr(ScorerConfig, name)()
    scorer = VLAADScorer(config, seed=0).eval()
    size = config.image_size
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (ticks, streams, size, size, 3), dtype=np.uint8)
    tokens = {
        mode: RiskToken(scorer, frame_stride=stride, cache=mode == "cached")
        for mode in ("cached", "uncached")
    }
    measure(tokens, frames[: stride * 2])  # warm-up: fill the buffers, let the allocator settle
    seconds = dict.fromkeys(tokens, 0.0)
    for token in tokens.values():
        token.reset_stats()
    for _ in range(repeats):
        for token in tokens.values():
            token.reset()
        for mode, value in measure(tokens, frames).items():
            seconds[mode] += value
    row = {"config": name, "streams": streams, "ticks": ticks * repeats, "stride": stride}
    for mode, token in tokens.items():
        stats = token.stats
        row[f"{mode}_ms_per_tick"] = 1e3 * seconds[mode] / (ticks * repeats)
        row[f"{mode}_backbone_calls_per_tick"] = stats["backbone_calls"] / stats["stream_ticks"]
        row[f"{mode}_preprocessed_per_tick"] = stats["frames_preprocessed"] / stats["stream_ticks"]
    row["ratio"] = row["cached_ms_per_tick"] / row["uncached_ms_per_tick"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--configs", nargs="+", default=["tiny", "base"], choices=["tiny", "embedded", "base"]
    )
    parser.add_argument(
        "--ticks", type=int, default=40, help="ticks per repeat (multiple of the stride)"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--streams", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = [
        bench(name, args.ticks, args.stride, args.repeats, args.streams) for name in args.configs
    ]
    print(
        f"vlaad-plugin {__version__}, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{args.threads} threads, stride {args.stride} (20 Hz ticks / 4 Hz frames), {args.streams} stream(s)"
    )
    print(
        "| config | uncached ms/tick | cached ms/tick | cached / uncached | backbone calls/tick (uncached → cached) | frames preprocessed/tick |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['config']} | {r['uncached_ms_per_tick']:.2f} | {r['cached_ms_per_tick']:.2f} | {r['ratio']:.3f} | "
            f"{r['uncached_backbone_calls_per_tick']:.2f} → {r['cached_backbone_calls_per_tick']:.2f} | "
            f"{r['uncached_preprocessed_per_tick']:.1f} → {r['cached_preprocessed_per_tick']:.1f} |"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "version": __version__,
                    "torch": torch.__version__,
                    "args": vars(args),
                    "rows": rows,
                },
                fh,
                indent=2,
            )


if __name__ == "__main__":
    main()
