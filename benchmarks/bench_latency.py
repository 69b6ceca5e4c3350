"""Per-tick latency of RiskToken in a 20 Hz loop: p50 / p99 / max, sync vs async, CPU.

    ./run python benchmarks/bench_latency.py --quick            # tiny + embedded, 30 ticks
    ./run python benchmarks/bench_latency.py [--configs tiny embedded base] [--streams 1 8]
        [--backends torch ort_fp32 ort_int8] [--modes sync async] [--threads 2] [--ticks 100]
        [--max-age 5 10] [--on-stale wait stale] [--workdir /tmp/vlaad-bench-latency] [--reuse]
        [--out results.json]
        [--manifest runs/x/manifest.jsonl --checkpoint runs/x]   # int8's AUC cost on real clips

The loop is paced like a real control loop: a tick starts every 50 ms (20 Hz; at once when the
previous tick overran), a frame enters every 5th tick (stride 5, 4 Hz), and the time of each
`token.step` call is recorded. "sync" scores within `step` (the default token); "async" is
`RiskToken(..., asynchronous=True, max_age=..., on_stale=...)`, which scores in a worker thread
and returns the newest finished score with its age (ticks since that score's newest frame
arrived). Each case (config x backend x streams x mode) runs alone, one after the other, so a
worker thread never competes with another case. Random weights (timing does not depend on them).
The machine's load average is printed before and after (other jobs share the CPU). The int8
accuracy cost is the max abs difference of probabilities against ORT fp32 (random and smooth
clips), and with `--manifest` the AUC difference on its clips. Exported models are written under
`--workdir` (base size: ~0.5 GB fp32), never into the repo.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer, __version__
from vlaad_plugin.export.onnx import export_onnx, quantize_int8
from vlaad_plugin.export.runtime import OnnxScorer
from vlaad_plugin.rates import DEFAULT_RATES

BACKENDS = ("torch", "ort_fp32", "ort_int8")
MODES = ("sync", "async")
QUICK = {"configs": ["tiny", "embedded"], "ticks": 30}


def smooth_clips(batch: int, size: int, seed: int) -> np.ndarray:
    """Smooth moving-blob clips `(B, 8, S, S, 3)` uint8: closer to camera frames than noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    out = np.empty((batch, 8, size, size, 3), np.uint8)
    for b in range(batch):
        centre, velocity, colour = (
            rng.uniform(0.3, 0.7, 2),
            rng.uniform(-0.03, 0.03, 2),
            rng.uniform(0, 1, 3),
        )
        for t in range(8):
            cy, cx = centre + t * velocity
            blob = np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / 0.01)[..., None]
            background = np.stack([0.4 + 0.1 * y, 0.4 + 0.1 * x, 0.4 + 0 * x], -1)
            out[b, t] = (255 * (background * (1 - blob) + colour * blob)).round().astype(np.uint8)
    return out


def paced_run(token: RiskToken, frames: np.ndarray, tick_s: float) -> tuple[np.ndarray, ...]:
    """Step `token` once per `tick_s` (20 Hz); per-tick `step` seconds `(T,)` and ages `(T, N)`."""
    seconds = np.zeros(len(frames))
    ages = np.zeros((len(frames), frames.shape[1]), dtype=np.int64)
    deadline = time.perf_counter()
    for t, frame in enumerate(frames):
        pause = deadline - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
        start = time.perf_counter()
        token.step(frame)
        seconds[t] = time.perf_counter() - start
        ages[t] = token.age
        deadline = max(deadline + tick_s, time.perf_counter())  # an overrun starts the next now
    return seconds, ages


def export_pair(scorer: VLAADScorer, workdir: Path, tag: str, frame_size, reuse: bool) -> dict:
    fp32, int8 = workdir / f"{tag}_fp32.onnx", workdir / f"{tag}_int8.onnx"
    info = {"fp32": fp32, "int8": int8}
    if not (reuse and fp32.is_file()):
        start = time.perf_counter()
        export_onnx(scorer, fp32, frame_size=frame_size)
        info["export_s"] = time.perf_counter() - start
    if not (reuse and int8.is_file()):
        start = time.perf_counter()
        quantize_int8(fp32, int8)
        info["quantize_s"] = time.perf_counter() - start
    info["fp32_mb"] = fp32.stat().st_size / 1e6
    info["int8_mb"] = int8.stat().st_size / 1e6
    return info


def accuracy(scorer: VLAADScorer, files: dict, size: int, options: dict) -> dict:
    """Max abs probability differences: ORT fp32 vs torch, ORT int8 vs ORT fp32."""
    clips = np.concatenate(
        [
            np.random.default_rng(1).integers(0, 256, (4, 8, size, size, 3), dtype=np.uint8),
            smooth_clips(4, size, seed=2),
        ]
    )
    p_torch = scorer.predict_proba(clips)
    p_fp32 = OnnxScorer(files["fp32"], **options).predict_proba(clips)
    p_int8 = OnnxScorer(files["int8"], **options).predict_proba(clips)
    return {
        "fp32_vs_torch_max_abs_diff": float(np.abs(p_fp32 - p_torch).max()),
        "int8_vs_fp32_max_abs_diff": float(np.abs(p_int8 - p_fp32).max()),
    }


def modes(args) -> list[tuple[str, dict]]:
    """(label, RiskToken options) per mode: sync, and async for every max_age x on_stale."""
    out = [("sync", {})] if "sync" in args.modes else []
    if "async" in args.modes:
        for max_age in args.max_age:
            for on_stale in args.on_stale:
                options = {"asynchronous": True, "max_age": max_age, "on_stale": on_stale}
                out.append((f"async {on_stale} max_age={max_age}", options))
    return out


def make_token(backend: str, mode: dict, scorer, files: dict, args, options: dict) -> RiskToken:
    kwargs = {"frame_stride": args.stride, **mode}
    if backend == "torch":
        return RiskToken(scorer, **kwargs)
    return RiskToken.from_onnx(files[backend.removeprefix("ort_")], **kwargs, **options)


def summarise(seconds: np.ndarray, ages: np.ndarray, args) -> dict:
    ms = 1e3 * seconds
    frame_ticks = np.arange(len(ms)) % args.stride == 0
    scored = (ages >= 0).all(axis=1)  # (T,) ticks where every stream had a score
    worst_age = ages[scored].max(axis=1) if scored.any() else np.full(1, -1)  # the oldest stream
    return {
        "ms_mean": float(ms.mean()),
        "ms_p50": float(np.percentile(ms, 50)),
        "ms_p99": float(np.percentile(ms, 99)),
        "ms_max": float(ms.max()),
        "ms_frame_tick_mean": float(ms[frame_ticks].mean()),
        "deadline_miss_fraction": float((ms > 1e3 * DEFAULT_RATES.tick_s).mean()),
        "age_p50": float(np.percentile(worst_age, 50)),
        "age_max": int(worst_age.max()),
        "ticks_without_score": int((~scored).sum()),
    }


def bench_config(name: str, args) -> list[dict]:
    config = getattr(ScorerConfig, name)()
    scorer = VLAADScorer(config, seed=0).eval()
    size = config.image_size
    needs_onnx = any(b != "torch" for b in args.backends)
    files = export_pair(scorer, args.workdir, name, size, args.reuse) if needs_onnx else {}
    options = {"intra_op_num_threads": args.threads, "inter_op_num_threads": 1}
    quality = accuracy(scorer, files, size, options) if needs_onnx else {}
    rows = []
    for streams in args.streams:
        frames = np.random.default_rng(streams).integers(
            0, 256, (args.ticks, streams, size, size, 3), dtype=np.uint8
        )
        for backend in args.backends:
            for mode, mode_options in modes(args):
                with make_token(backend, mode_options, scorer, files, args, options) as token:
                    paced_run(token, frames[: args.stride], DEFAULT_RATES.tick_s)  # warm-up
                    token.reset()
                    seconds, ages = paced_run(token, frames, DEFAULT_RATES.tick_s)
                row = {"config": name, "backend": backend, "streams": streams, "mode": mode}
                row.update(ticks=args.ticks, stride=args.stride, **summarise(seconds, ages, args))
                row.update(quality, export_s=files.get("export_s"))
                rows.append(row)
                print(_row_text(row), flush=True)
    return rows


HEADER = (
    "| config | backend | streams | mode | mean ms | p50 ms | p99 ms | max ms | frame-tick ms "
    "| ticks > 50 ms | age p50 | age max | ticks without a score |\n|" + "---|" * 13
)


def _row_text(row: dict) -> str:
    return (
        f"| {row['config']} | {row['backend']} | {row['streams']} | {row['mode']} | "
        + " | ".join(
            f"{row[k]:.2f}" for k in ("ms_mean", "ms_p50", "ms_p99", "ms_max", "ms_frame_tick_mean")
        )
        + f" | {100 * row['deadline_miss_fraction']:.0f} % | {row['age_p50']:.0f} | "
        f"{row['age_max']} | {row['ticks_without_score']} |"
    )


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return f"load average {os.getloadavg()}"


def manifest_auc(args) -> dict:
    """AUC of fp32 vs int8 ORT on a manifest's clips (bag logit: LSE pooling over snippets)."""
    from vlaad_plugin.data import load_clip, read_manifest
    from vlaad_plugin.training.metrics import roc_auc
    from vlaad_plugin.windows import make_snippets

    scorer = VLAADScorer.from_pretrained(args.checkpoint)
    records = [r for r in read_manifest(args.manifest) if r.split == args.split]
    if not records:
        raise SystemExit(f"{args.manifest}: no clips in split {args.split!r}")
    root = Path(args.manifest).parent
    first = load_clip(records[0], root)
    frame_size = tuple(first.shape[1:3])
    files = export_pair(scorer, args.workdir, "checkpoint", frame_size, args.reuse)
    options = {"intra_op_num_threads": args.threads, "inter_op_num_threads": 1}
    models = {k: OnnxScorer(files[k], **options) for k in ("fp32", "int8")}
    gamma, k = scorer.config.mil_gamma, scorer.num_frames
    labels, scores, probs = [], {"fp32": [], "int8": []}, {"fp32": [], "int8": []}
    for record in records:
        bag = make_snippets(load_clip(record, root), k, scorer.config.snippet_stride)  # (T, K, ...)
        labels.append(record.label == "collision")
        for key, model in models.items():
            logits = model.score_clips(bag).astype(np.float64)  # (T,)
            pooled = (np.logaddexp.reduce(gamma * logits) - np.log(len(logits))) / gamma
            scores[key].append(pooled)
            probs[key].append(1 / (1 + np.exp(-logits)))
    labels = np.asarray(labels)
    auc = {key: roc_auc(labels, np.asarray(v)) for key, v in scores.items()}
    diff = max(
        float(np.abs(a - b).max()) for a, b in zip(probs["fp32"], probs["int8"], strict=True)
    )
    return {
        "manifest": str(args.manifest),
        "split": args.split,
        "clips": len(records),
        "auc_fp32": auc["fp32"],
        "auc_int8": auc["int8"],
        "auc_cost": auc["fp32"] - auc["int8"],
        "snippet_prob_max_abs_diff": diff,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny + embedded, 40 ticks")
    parser.add_argument("--configs", nargs="*", default=["tiny", "embedded"])
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--streams", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--ticks", type=int, default=100, help="measured ticks per case")
    parser.add_argument("--stride", type=int, default=DEFAULT_RATES.frame_stride)
    parser.add_argument(
        "--max-age", nargs="+", type=int, default=[5], help="async: RiskToken max_age values"
    )
    parser.add_argument(
        "--on-stale", nargs="+", default=["wait"], choices=["wait", "stale"], help="async modes"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--workdir", type=Path, default=Path(tempfile.gettempdir()) / "vlaad-bench-latency"
    )
    parser.add_argument("--reuse", action="store_true", help="reuse exported files in --workdir")
    parser.add_argument("--manifest", type=Path, default=None)
    parser.add_argument("--checkpoint", type=Path, default=None, help="scorer dir for --manifest")
    parser.add_argument("--split", default="val")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = parser.parse_args()
    if args.quick:
        args.configs, args.ticks = QUICK["configs"], QUICK["ticks"]
    if args.manifest is not None and args.checkpoint is None:
        parser.error(
            "--manifest needs --checkpoint (a trained scorer: AUC of random weights is noise)"
        )
    torch.set_num_threads(args.threads)
    args.workdir.mkdir(parents=True, exist_ok=True)
    import onnxruntime  # the [onnx] extra

    conditions = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "threads": args.threads,
        "uptime_start": _uptime(),
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "vlaad_plugin": __version__,
        "device": "cpu",
        "max_age": args.max_age,
        "on_stale": args.on_stale,
    }
    print(f"conditions: {json.dumps(conditions)}", flush=True)
    print(HEADER, flush=True)
    rows = [row for name in args.configs for row in bench_config(name, args)]
    conditions["uptime_end"] = _uptime()
    result = {"conditions": conditions, "rows": rows}
    if args.manifest is not None:
        result["int8_auc"] = manifest_auc(args)
        print(f"int8 AUC cost: {json.dumps(result['int8_auc'])}")
    print(f"uptime at start: {conditions['uptime_start']}")
    print(f"uptime at end:   {conditions['uptime_end']}")
    if args.out is not None:
        text = json.dumps(result, indent=2, default=str) + "\n"
        fd, tmp = tempfile.mkstemp(dir=args.out.parent or ".", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
