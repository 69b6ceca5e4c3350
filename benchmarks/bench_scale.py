"""Speed-up from 1 to 2 local workers / processes: Ray shards and torchrun (DDP) training, one run.

    ./run python benchmarks/bench_scale.py                      # all parts, results JSON on stdout
    ./run python benchmarks/bench_scale.py --parts ray --tasks 8 --out runs/bench_scale.json

Parts:

- ``ray``: ``--tasks`` CPU-bound stand-in shards (`smoke.busy_shard`, fixed numpy work) through
  `RayExecutor` with ``max_workers`` 1 then 2, on one local Ray (2 CPUs), after a warm-up round
  (worker start-up excluded; Ray's own start-up is reported apart); then 4 one-second sleeps
  with 1 and 2 workers (task overlap alone, whatever CPU is free).
- ``collect``: the real `vlaad_plugin.collect.collect` (a small config, ``--collect-episodes``
  failure episodes) through `RayExecutor` with 1 then 2 tasks in flight (both workers have
  imported the collection stack first).
- ``ddp``: `vlaad_plugin.distributed.ddp` under ``torchrun --nproc_per_node`` 1 then 2 (gloo, one
  thread per process) on a synthetic manifest with the tiny backbone: the sharded embedding pass
  and head training, from the run's ``ddp.json``, plus the command's wall time.

The machine's load average and the kernel's ``sched_autogroup_enabled`` are recorded: with
autogroup scheduling on a saturated machine, each login session gets a fair share of the CPU
however many processes it runs, so a second local worker cannot get more CPU time.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The parts import the project inside their functions on purpose: `main` sets OMP_NUM_THREADS
# first, and numpy / torch read it once, when they are first imported.


def _ray_part(tasks: int, iterations: int) -> dict:
    from vlaad_plugin.distributed.smoke import busy_shard
    from vlaad_plugin.executors import RayExecutor

    t0 = time.perf_counter()
    owner = RayExecutor(None, num_cpus=2)
    startup = time.perf_counter() - t0
    fn = functools.partial(busy_shard, iterations=iterations)
    shards = [("bench", i) for i in range(tasks)]
    list(owner(fn, shards[:2]))  # warm-up: both workers started and have imported numpy
    out = {"ray_startup_s": startup, "tasks": tasks, "iterations_per_task": iterations}
    for workers in (1, 2):
        ex = RayExecutor(max_workers=workers)
        t = time.perf_counter()
        results = list(ex(fn, shards))
        out[f"wall_s_{workers}"] = time.perf_counter() - t
        out[f"checksum_{workers}"] = sum(r["checksum"] for r in results)
        ex.shutdown()
    out["speedup"] = out["wall_s_1"] / out["wall_s_2"]
    out["same_results"] = out["checksum_1"] == out["checksum_2"]
    # Overlap alone, independent of free CPU: 4 tasks that each sleep 1 s.
    for workers in (1, 2):
        ex = RayExecutor(max_workers=workers)
        t = time.perf_counter()
        list(ex(time.sleep, [1.0] * 4))
        out[f"sleep_4x1s_wall_s_{workers}"] = time.perf_counter() - t
        ex.shutdown()
    return out, owner


def _collect_part(episodes: int) -> dict:
    from vlaad_plugin.collect import CollectConfig, collect, make_shards
    from vlaad_plugin.distributed.smoke import warm_worker
    from vlaad_plugin.executors import RayExecutor

    cfg = CollectConfig(
        name="bench-scale", scenarios=("highway-blocked",), train_variants=(0,), val_variants=(3,),
        failure_episodes=episodes, val_failure_episodes=1, normal_episodes=2,
        val_normal_episodes=1, failure_max_s=8.0, normal_episode_s=6.0, normal_stride_frames=4,
        normal_clips_per_episode=1, clip_frames=12, control_hz=4, simulation_hz=4,
        frame_size=64, augment=1, base_range_s=(0.75, 2.25),
    )  # fmt: skip
    out = {"shards": len(make_shards(cfg)), "config": cfg.to_dict()}
    # Both workers import the collection stack first (each collection shard then runs warm).
    mods = ("vlaad_plugin.collect.shards", "vlaad_plugin.sim", "highway_env")
    pids = list(RayExecutor(max_workers=2)(functools.partial(warm_worker, mods), [2.0, 2.0]))
    out["warmed_workers"] = len(set(pids))
    with tempfile.TemporaryDirectory() as tmp:
        manifests = []
        for workers in (1, 2):
            ex = RayExecutor(max_workers=workers)
            t = time.perf_counter()
            s = collect(cfg, Path(tmp) / f"w{workers}", executor=ex, progress=False)
            out[f"wall_s_{workers}"] = time.perf_counter() - t
            out[f"frames_per_s_{workers}"] = s.frames_simulated / out[f"wall_s_{workers}"]
            manifests.append((Path(tmp) / f"w{workers}" / "manifest.jsonl").read_bytes())
            ex.shutdown()
        out["identical_manifests"] = manifests[0] == manifests[1]
    out["speedup"] = out["wall_s_1"] / out["wall_s_2"]
    return out


def _ddp_part(clips: int, frames: int, epochs: int) -> dict:
    from vlaad_plugin.collect.runner import run_shards
    from vlaad_plugin.config import ScorerConfig
    from vlaad_plugin.data import read_manifest
    from vlaad_plugin.distributed.smoke import hashed_caption_embeddings, synthetic_shard
    from vlaad_plugin.scorer import VLAADScorer
    from vlaad_plugin.training.cache import caption_cache

    out: dict = {"clips": clips, "frames_per_clip": frames, "epochs": epochs, "backbone": "tiny"}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        shards = [("bench", i) for i in range(clips // 2)]
        run_shards(functools.partial(synthetic_shard, out_dir=root / "data", frames=frames,
                                     size=64), shards, manifest=root / "data/manifest.jsonl",
                   progress=False)  # fmt: skip
        VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"), seed=0).save_pretrained(root / "bb")
        # Stand-in caption embeddings under MiniLM's cache id: no text model is loaded or timed.
        caps = [r.caption for r in read_manifest(root / "data/manifest.jsonl")]
        for nproc in (1, 2):
            caption_cache(caps, "minilm-all-MiniLM-L6-v2", hashed_caption_embeddings,
                          root / f"cache{nproc}")  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        for nproc in (1, 2):
            cmd = [
                sys.executable, "-m", "torch.distributed.run", "--standalone",
                f"--nproc_per_node={nproc}", "-m", "vlaad_plugin.distributed.ddp",
                "--manifest", str(root / "data/manifest.jsonl"), "--backbone", str(root / "bb"),
                "--out", str(root / f"run{nproc}"), "--cache-dir", str(root / f"cache{nproc}"),
                "--variants", "full", "--epochs", str(epochs), "--batch-size", "16",
                "--no-progress",
            ]  # fmt: skip
            t = time.perf_counter()
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t
            if proc.returncode != 0:
                raise RuntimeError(
                    f"torchrun --nproc_per_node={nproc} failed:\n{proc.stderr[-3000:]}"
                )
            info = json.loads((root / f"run{nproc}" / "ddp.json").read_text())
            out[f"command_wall_s_{nproc}"] = wall
            out[f"embedding_s_{nproc}"] = info["timings_s"]["embedding"]
            out[f"head_training_s_{nproc}"] = info["timings_s"]["head_training"]
        for key in ("command_wall_s", "embedding_s", "head_training_s"):
            out[f"speedup_{key}"] = out[f"{key}_1"] / out[f"{key}_2"]
    return out


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--parts", default="ray,collect,ddp", help="comma-separated: ray,collect,ddp")
    p.add_argument("--tasks", type=int, default=8, help="ray part: stand-in shards")
    p.add_argument("--iterations", type=int, default=20000, help="ray part: work per shard")
    p.add_argument("--collect-episodes", type=int, default=6, help="collect part: failure episodes")
    p.add_argument("--clips", type=int, default=64, help="ddp part: clips in the manifest")
    p.add_argument("--frames", type=int, default=40, help="ddp part: frames per clip")
    p.add_argument("--epochs", type=int, default=20, help="ddp part: head-training epochs")
    p.add_argument("--out", type=Path, default=None, help="also write the results JSON here")
    args = p.parse_args(argv)
    parts = {x.strip() for x in args.parts.split(",") if x.strip()}
    unknown = sorted(parts - {"ray", "collect", "ddp"})
    if unknown:
        p.error(f"--parts: unknown {unknown}; expected some of ray,collect,ddp")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    result: dict = {
        "argv": sys.argv,
        "cpu_count": os.cpu_count(),
        "load_average_start": os.getloadavg(),
        "sched_autogroup_enabled": _read("/proc/sys/kernel/sched_autogroup_enabled"),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    owner = None
    try:
        if "ray" in parts or "collect" in parts:
            import ray

            result["ray_version"] = ray.__version__
            result["ray"], owner = _ray_part(args.tasks, args.iterations)
            if "ray" not in parts:
                result.pop("ray")
        if "collect" in parts:
            print(json.dumps(result, default=str), file=sys.stderr, flush=True)
            result["collect"] = _collect_part(args.collect_episodes)
    finally:
        if owner is not None:
            owner.shutdown()
    if "ddp" in parts:
        print(json.dumps(result, default=str), file=sys.stderr, flush=True)
        result["ddp"] = _ddp_part(args.clips, args.frames, args.epochs)
    result["load_average_end"] = os.getloadavg()
    text = json.dumps(result, indent=2, default=str)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(f".{args.out.name}.tmp-{os.getpid()}")
        tmp.write_text(text + "\n")
        os.replace(tmp, args.out)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
