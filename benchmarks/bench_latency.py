"""Per-tick latency of RiskToken: torch eager vs ONNX Runtime fp32 vs ONNX Runtime int8, CPU.

    ./run python benchmarks/bench_latency.py [--configs tiny base] [--streams 1 8] [--threads 2]
        [--ticks 40] [--workdir /tmp/vlaad-bench-latency] [--out results.json]
        [--manifest runs/x/manifest.jsonl --checkpoint runs/x]   # int8's AUC cost on real clips

20 Hz control ticks with a 4 Hz frame (stride 5): the backbone runs on one tick in five, the other
four return the cached token; "ms/tick" is the amortised cost (total time / ticks) for all streams
together (wall clock), and "CPU ms/tick" the CPU time of the same ticks (with `--threads 1`
the calling thread's: robust to other load on a shared machine). The three backends step the same frames, alternating tick by tick, so machine noise
hits them alike; ratios come from the same run. Random weights unless `--checkpoint` (timing does
not depend on them). The int8 accuracy cost is the max abs difference of probabilities against
ORT fp32 (random and smooth clips), and with `--manifest` the AUC difference on its clips.
Exported models are written under `--workdir` (base size: ~0.5 GB fp32), never into the repo.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer, __version__
from vlaad_plugin.export.onnx import export_onnx, quantize_int8
from vlaad_plugin.export.runtime import OnnxScorer

BACKENDS = ("torch", "ort_fp32", "ort_int8")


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


def measure(tokens: dict[str, RiskToken], frames: np.ndarray, cpu_clock) -> dict[str, np.ndarray]:
    """Per-tick (wall, CPU) seconds for every token, stepping all of them on each tick in turn."""
    wall = {name: np.zeros(len(frames)) for name in tokens}
    cpu = {name: np.zeros(len(frames)) for name in tokens}
    for t, frame in enumerate(frames):
        for name, token in tokens.items():
            start, start_cpu = time.perf_counter(), cpu_clock()
            token.step(frame)
            wall[name][t] = time.perf_counter() - start
            cpu[name][t] = cpu_clock() - start_cpu
    return {"wall": wall, "cpu": cpu}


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


def bench_config(name: str, args) -> list[dict]:
    config = getattr(ScorerConfig, name)()
    scorer = VLAADScorer(config, seed=0).eval()
    size = config.image_size
    files = export_pair(scorer, args.workdir, name, size, args.reuse)
    options = {"intra_op_num_threads": args.threads, "inter_op_num_threads": 1}
    ort = {
        "ort_fp32": OnnxScorer(files["fp32"], **options),
        "ort_int8": OnnxScorer(files["int8"], **options),
    }
    clips = np.concatenate(
        [
            np.random.default_rng(1).integers(0, 256, (4, 8, size, size, 3), dtype=np.uint8),
            smooth_clips(4, size, seed=2),
        ]
    )
    p_torch = scorer.predict_proba(clips)
    p_fp32 = ort["ort_fp32"].predict_proba(clips)
    p_int8 = ort["ort_int8"].predict_proba(clips)
    accuracy = {
        "fp32_vs_torch_max_abs_diff": float(np.abs(p_fp32 - p_torch).max()),
        "int8_vs_fp32_max_abs_diff": float(np.abs(p_int8 - p_fp32).max()),
    }
    del ort
    rows = []
    stride, ticks = args.stride, args.ticks
    for streams in args.streams:
        frames = np.random.default_rng(streams).integers(
            0, 256, (ticks, streams, size, size, 3), dtype=np.uint8
        )
        tokens = {"torch": RiskToken(scorer, frame_stride=stride)}
        tokens["ort_fp32"] = RiskToken.from_onnx(files["fp32"], frame_stride=stride, **options)
        tokens["ort_int8"] = RiskToken.from_onnx(files["int8"], frame_stride=stride, **options)
        # One thread: all work runs on the calling thread, so its CPU time (thread_time) is the
        # compute cost whatever else the machine runs; with more threads, process CPU time.
        cpu_clock = time.thread_time if args.threads == 1 else time.process_time
        measure(tokens, frames[: 2 * stride], cpu_clock)  # warm-up: fill buffers, settle
        for token in tokens.values():
            token.reset()
        timing = measure(tokens, frames, cpu_clock)
        seconds = timing["wall"]
        frame_ticks = np.arange(ticks) % stride == 0
        row = {"config": name, "streams": streams, "ticks": ticks, "stride": stride}
        for backend in BACKENDS:
            s = seconds[backend]
            row[f"{backend}_ms_per_tick"] = 1e3 * s.mean()
            row[f"{backend}_ms_frame_tick"] = 1e3 * s[frame_ticks].mean()
            row[f"{backend}_ms_cached_tick"] = 1e3 * s[~frame_ticks].mean()
            row[f"{backend}_cpu_ms_per_tick"] = 1e3 * timing["cpu"][backend].mean()
        row["fp32_over_torch"] = row["ort_fp32_ms_per_tick"] / row["torch_ms_per_tick"]
        row["int8_over_torch"] = row["ort_int8_ms_per_tick"] / row["torch_ms_per_tick"]
        row.update(accuracy)
        row["export_s"] = files.get("export_s")
        row["fp32_mb"], row["int8_mb"] = files["fp32_mb"], files["int8_mb"]
        rows.append(row)
        print(_row_text(row), flush=True)
        del tokens
    return rows


def _row_text(row: dict) -> str:
    return (
        f"| {row['config']} | {row['streams']} | "
        + " | ".join(f"{row[f'{b}_ms_per_tick']:.2f}" for b in BACKENDS)
        + f" | {row['fp32_over_torch']:.2f} | {row['int8_over_torch']:.2f} | "
        + " | ".join(f"{row[f'{b}_cpu_ms_per_tick']:.2f}" for b in BACKENDS)
        + " | "
        + " | ".join(f"{row[f'{b}_ms_frame_tick']:.1f}" for b in BACKENDS)
        + f" | {row['int8_vs_fp32_max_abs_diff']:.2g} |"
    )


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
    parser.add_argument("--configs", nargs="*", default=["tiny", "base"])
    parser.add_argument("--streams", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--ticks", type=int, default=40, help="measured ticks per case")
    parser.add_argument("--stride", type=int, default=5, help="ticks per frame (20 Hz / 4 Hz)")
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
    if args.manifest is not None and args.checkpoint is None:
        parser.error(
            "--manifest needs --checkpoint (a trained scorer: AUC of random weights is noise)"
        )
    torch.set_num_threads(args.threads)
    args.workdir.mkdir(parents=True, exist_ok=True)
    conditions = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "threads": args.threads,
        "load_average_start": os.getloadavg(),
        "torch": torch.__version__,
        "vlaad_plugin": __version__,
        "device": "cpu",
    }
    import onnxruntime

    conditions["onnxruntime"] = onnxruntime.__version__
    print(f"conditions: {json.dumps(conditions)}", flush=True)
    print(
        "| config | streams | torch ms/tick | ORT fp32 ms/tick | ORT int8 ms/tick | fp32/torch | "
        "int8/torch | torch CPU ms/tick | fp32 CPU ms/tick | int8 CPU ms/tick | "
        "torch ms frame tick | fp32 ms frame tick | int8 ms frame tick | int8 max abs dp |\n|"
        + "---|"
        * 14,
        flush=True,
    )
    rows = [row for name in args.configs for row in bench_config(name, args)]
    conditions["load_average_end"] = os.getloadavg()
    result = {"conditions": conditions, "rows": rows}
    if args.manifest is not None:
        result["int8_auc"] = manifest_auc(args)
        print(f"int8 AUC cost: {json.dumps(result['int8_auc'])}")
    print(f"load average at end: {conditions['load_average_end']}")
    if args.out is not None:
        text = json.dumps(result, indent=2, default=str) + "\n"
        fd, tmp = tempfile.mkstemp(dir=args.out.parent or ".", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
