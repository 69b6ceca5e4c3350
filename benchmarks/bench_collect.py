"""Collection throughput with 1 vs 2 worker processes, measured in one run.

    ./run python benchmarks/bench_collect.py --preset quick --max-shards 16 [--workers 1 2] [--out F.json]

Collects the same shards once per worker count into temporary folders, reports rendered frames
per second of wall time (episode frames, i.e. simulated 4 Hz frames, not clip frames) and checks
that the manifests are identical (the result must not depend on the worker count).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="smoke")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--max-shards", type=int, default=None, help="only the first N shards")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # Imported after OMP_NUM_THREADS is set: torch reads it once, when it is first imported.
    from vlaad_plugin._version import __version__
    from vlaad_plugin.collect import collect, preset

    config = preset(args.preset)
    rows, manifests = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            out = os.path.join(tmp, f"w{w}")
            t0 = time.perf_counter()
            s = collect(config, out, workers=w, progress=False, max_shards=args.max_shards)
            wall = time.perf_counter() - t0
            with open(os.path.join(out, "manifest.jsonl")) as fh:
                manifests.append(fh.read())
            rows.append(
                {
                    "workers": w,
                    "wall_s": round(wall, 2),
                    "frames": s.frames_simulated,
                    "clips": s.clips_total,
                    "frames_per_s": round(s.frames_simulated / wall, 2),
                }
            )
            print(
                f"workers={w}: {s.frames_simulated} frames, {s.clips_total} clips in {wall:.1f} s -> {s.frames_simulated / wall:.1f} frames/s",
                flush=True,
            )
    identical = all(m == manifests[0] for m in manifests)
    speedup = rows[-1]["frames_per_s"] / rows[0]["frames_per_s"] if len(rows) > 1 else 1.0
    print(
        f"scaling {args.workers[0]} -> {args.workers[-1]} workers: x{speedup:.2f}; manifests identical: {identical}"
    )
    if args.out:
        payload = {
            "config": config.to_dict(),
            "max_shards": args.max_shards,
            "version": __version__,
            "cpu_count": os.cpu_count(),
            "results": rows,
            "speedup": round(speedup, 3),
            "identical_manifests": identical,
        }
        tmp_path = args.out + ".tmp"
        with open(tmp_path, "w") as fh:
            json.dump(payload, fh, indent=2)
        os.replace(tmp_path, args.out)
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
