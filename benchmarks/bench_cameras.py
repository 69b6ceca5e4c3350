"""Pre-impact streaming AUC/AP of trained scorers per camera: the project's render and stock ones.

    OMP_NUM_THREADS=1 ./run python benchmarks/bench_cameras.py \
        --scorer highway-cameras highway-embedded mine=runs/my-scorer \
        --episodes 16 --stock-episodes 32 --max-frames 80 --out cameras.json

Runs `RiskToken` causally (one 4 Hz frame per step) for each scorer over the same episodes:

- ``vlaad_plugin.sim`` held-out seeds of all five scenarios, filmed twice: with the project's
  own render, and with the stock highway-env camera of the matching env
  (`vlaad_plugin.sim.stock_camera`: the same episodes, only the camera differs);
- stock `highway-fast-v0`, `merge-v0`, `roundabout-v0`, `intersection-v0` with their own
  `render_mode="rgb_array"` frames at the defaults; ``--squashed`` adds them resized to the
  scorer's training size.

Who drives (``--drivers``):

- ``matched`` (the default): one driver for every episode of a world, so a crash and a
  crash-free episode differ only in how the episode went, never in who drove. The sim: the
  degraded expert on every seed. The stock envs: highway-env's own IDM/MOBIL driving the ego,
  with lapses (`LAPSE`; `vlaad_plugin.collect.stock_envs`, also the driver of `vlaad
  collect-stock`): after a 3 s grace period, onsets at 0.3 Hz, each 2-6 s long, during
  which it keeps its lane, ignores the traffic and accelerates at 3 m/s^2. Over 16 probe seeds
  (2000-2015, not the benchmark's) it crashed in 10 highway-fast, 7 merge, 4 roundabout and
  13 intersection episodes; the figures were chosen on crash rates only, before any scorer ran.
- ``split``: the earlier design, a failing driver on even seeds and a careful one on odd seeds
  (the sim: degraded expert / expert, as `vlaad collect` drives; the stock envs: uniformly
  random meta-actions / IDM). Crashes then come almost only from the failing driver, so a
  scorer that tells the drivers apart scores well without seeing danger.

Per render: risk mean and range, the share of ticks above the scorer's threshold, the pre-impact
tick AUC (with a 95 % bootstrap interval over episodes) and AP (the ``--horizon-s`` seconds
before a crash vs every tick of crash-free episodes) with the episodes, crashes and ticks they
rest on, whether the foreign-frame check warned, and how far the frames sit from its thresholds
(largest colour z-score against the nearest family, largest window embedding score over the
training maximum; `vlaad_plugin.frames`). Only the policy clock is changed in the stock envs
(4 Hz, as the scorer's frames). A scorer without recorded frame statistics gets them measured
from its training manifest first (in memory only; one family per source and frame size).
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
import warnings
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np  # noqa: E402

from vlaad_plugin import pretrained  # noqa: E402
from vlaad_plugin.collect.stock_envs import LAPSE, ROAD_TYPES, stock_episode  # noqa: E402

STOCK = tuple(ROAD_TYPES)  # highway-fast-v0, merge-v0, roundabout-v0, intersection-v0
SIM = ("highway", "highway-blocked", "merge", "roundabout", "intersection")
SIM_SEED = 9_000_000  # far from every collection seed (held out)
OWN, OWN_STOCK = "vlaad_plugin.sim, own render", "vlaad_plugin.sim, stock camera"
DRIVERS = ("matched", "split")


def _family_stats(manifest: str, cache, max_clips: int = 16):
    """`FrameStats` with one family per (source, frame size) of the training clips (the
    multi-camera counterpart of `training_frame_stats`, which records one size only)."""
    from vlaad_plugin.data import load_clip
    from vlaad_plugin.frames import FrameStats
    from vlaad_plugin.training.cache import load_manifest

    man = load_manifest(manifest)
    index = {cid: i for i, cid in enumerate(cache.clip_ids)}
    train = [r for r in man.records if r.split == "train" and r.clip_id in index]
    groups: dict[tuple, list] = {}
    for r in train:
        groups.setdefault((r.source, str(r.meta.get("frame_size"))), []).append(r)
    families = []
    for (source, _), recs in groups.items():
        picks = np.unique(np.linspace(0, len(recs) - 1, min(max_clips, len(recs))).round())
        frames = np.concatenate([load_clip(recs[int(i)], man.root) for i in picks])
        name = "stock highway-env renders" if source.endswith("-stock") else (
            "top-down renders of vlaad_plugin.sim")  # fmt: skip
        families.append((name, frames))
    embeddings = np.concatenate([cache.bag(index[r.clip_id]).double().numpy() for r in train])
    return FrameStats.measure_families(families, embeddings)


def _load_scorer(path: str, cache_dir: str | None):
    import torch

    from vlaad_plugin.scorer import VLAADScorer
    from vlaad_plugin.training.cache import embedding_cache, load_manifest

    torch.set_num_threads(1)
    scorer = VLAADScorer.from_pretrained(path).eval()
    if scorer.frame_stats is None:
        manifest = scorer.provenance["manifest"]
        man = load_manifest(manifest)
        cache = embedding_cache(scorer, man, cache_dir or man.root / ".vlaad-cache",
                                progress=False)  # fmt: skip
        scorer.frame_stats = _family_stats(manifest, cache)
    return scorer


def _stock_episode(env_id: str, seed: int, max_frames: int, drivers: str, scaling: float):
    """(frames (L, H, W, 3), crash frame or None) of one stock episode: highway-env's own
    `IDMVehicle` drives the ego with lapses on every seed (``matched``), or without lapses on odd
    seeds and uniformly random meta-actions, no IDM, on even seeds (``split``)
    (`vlaad_plugin.collect.stock_envs.stock_episode`, the driver of `vlaad collect-stock`)."""
    driver = "lapsing" if drivers == "matched" else ("random" if seed % 2 == 0 else "idm")
    ep = stock_episode(env_id, seed, max_frames, driver=driver, scaling=scaling)
    return ep.frames, ep.crash


def _sim_episode(scenario: str, seed: int, max_frames: int, size: int, drivers: str):
    """(own-render frames, stock-camera frames, crash frame or None) of one held-out episode:
    the degraded expert drives every seed (``matched``), or the even ones with the expert on odd
    seeds (``split``)."""
    from vlaad_plugin.policies.expert import DegradedExpert, PrivilegedExpert
    from vlaad_plugin.sim import make_env, render_camera, render_frame, stock_camera

    env = make_env(scenario, seed=seed, frame_size=size, observation="none", control_hz=4,
                   frame_hz=4, simulation_hz=8)  # fmt: skip
    env.reset(seed=seed)
    camera = stock_camera(scenario)
    careful = drivers == "split" and seed % 2 == 1
    agent = PrivilegedExpert() if careful else DegradedExpert(seed=seed)
    agent.reset()
    own, stock, crash = [render_frame(env)], [render_camera(env, camera)], None
    for t in range(max_frames - 1):
        _, _, terminated, truncated, info = env.step(agent(env))
        own.append(render_frame(env))
        stock.append(render_camera(env, camera))
        if info.get("crashed"):
            crash = t + 1
            break
        if terminated or truncated:
            break
    env.close()
    return np.stack(own), np.stack(stock), crash


def _squash(frames: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(f).resize((size, size))) for f in frames])


def _run_token(scorer, frames: np.ndarray) -> tuple[np.ndarray, list[str]]:
    from vlaad_plugin.frames import ForeignFramesWarning
    from vlaad_plugin.token import RiskToken

    token = RiskToken(scorer, frame_stride=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ForeignFramesWarning)
        risk = np.array([token.step(f) for f in frames], dtype=np.float64)
    return risk, [str(w.message) for w in caught if w.category is ForeignFramesWarning]


def _record(scorer, frames: np.ndarray, crash: int | None) -> dict:
    risk, warned = _run_token(scorer, frames)
    warning = warned[0] if warned else None
    return {"risk": risk, "crash": crash, "warning": warning, "margins": _margins(scorer, frames)}


def _margins(scorer, frames: np.ndarray) -> tuple[float, float]:
    """(largest colour z-score over the frames against the nearest family, largest embedding
    score / training maximum over windows every 8 frames): how far the frames sit from the
    foreign-frame thresholds."""
    import torch

    from vlaad_plugin.frames import colour_scores, embedding_scores
    from vlaad_plugin.windows import causal_window

    s = scorer.frame_stats
    k = scorer.num_frames
    first = min(k, len(frames)) - 1  # a short episode: one padded window
    windows = np.stack([causal_window(frames[: t + 1], k) for t in range(first, len(frames), 8)])
    with torch.inference_mode():
        embeds = scorer.embed_clips(windows).double().numpy()  # (M, P)
    ratio = float(embedding_scores(s, embeds).max() / s.embedding_score_max)
    return float(colour_scores(s, frames).max()), ratio


def _pooled(pos: list, neg: list) -> tuple[np.ndarray, np.ndarray]:
    """(labels, scores) of pre-impact ticks (1) and crash-free episodes' ticks (0)."""
    n_pos, n_neg = sum(map(len, pos)), sum(map(len, neg))
    return np.concatenate([np.ones(n_pos), np.zeros(n_neg)]), np.concatenate(pos + neg)


def _auc_ci(pos: list, neg: list, resamples: int = 1000, seed: int = 0) -> list[float]:
    """95 % percentile bootstrap interval of the pre-impact AUC over episodes: crash and
    crash-free episodes resampled separately, each with all its ticks (seeded)."""
    from vlaad_plugin.training.metrics import roc_auc

    rng = np.random.default_rng(seed)
    aucs = []
    for _ in range(resamples):
        p = [pos[i] for i in rng.integers(0, len(pos), len(pos))]
        n = [neg[i] for i in rng.integers(0, len(neg), len(neg))]
        aucs.append(roc_auc(*_pooled(p, n)))
    return [float(q) for q in np.quantile(aucs, [0.025, 0.975])]


def _summary(episodes, threshold: float, horizon: int) -> dict:
    from vlaad_plugin.training.metrics import roc_auc
    from vlaad_plugin.training.streaming import average_precision

    risk = np.concatenate([e["risk"] for e in episodes])
    pos = [e["risk"][max(0, e["crash"] - horizon) : e["crash"]] for e in episodes if e["crash"]]
    neg = [e["risk"] for e in episodes if e["crash"] is None]
    auc = ap = ci = None
    n_pos, n_neg = sum(map(len, pos)), sum(map(len, neg))
    if pos and neg:
        labels, scores = _pooled(pos, neg)
        auc, ap, ci = roc_auc(labels, scores), average_precision(labels, scores), _auc_ci(pos, neg)
    warned = [e["warning"] for e in episodes if e["warning"]]
    return {
        "episodes": len(episodes),
        "crashes": len(pos),
        "crash_free_episodes": len(neg),
        "ticks": int(risk.size),
        "pre_impact_ticks": n_pos,
        "negative_ticks": n_neg,
        "risk_mean": float(risk.mean()),
        "risk_min": float(risk.min()),
        "risk_max": float(risk.max()),
        "above_threshold": float((risk > threshold).mean()),
        "pre_impact_auc": auc,
        "pre_impact_auc_ci95": ci,
        "pre_impact_ap": ap,
        "colour_z_max": max(e["margins"][0] for e in episodes),
        "embedding_ratio_max": max(e["margins"][1] for e in episodes),
        "warned_episodes": len(warned),
        "warning": warned[0] if warned else None,
    }


def _episodes(args, size: int) -> list[tuple[tuple[str, ...], np.ndarray, int | None]]:
    """Every episode once: (the renders it counts for, frames, crash frame or None)."""
    eps = []
    # the project's render first: intersection-v0 overwrites IDM class attributes process-wide
    for scenario in SIM:
        for ep in range(args.episodes):
            own, stock, crash = _sim_episode(scenario, SIM_SEED + ep, args.max_frames, size,
                                             args.drivers)  # fmt: skip
            eps.append(((OWN,), own, crash))
            eps.append(((OWN_STOCK, f"{OWN_STOCK} ({scenario})"), stock, crash))
    for env_id, scaling in itertools.product(args.stock_envs, args.stock_scaling):
        render = (
            f"{env_id} stock default" if scaling == 1 else f"{env_id} stock, scaling ×{scaling:g}"
        )
        for ep in range(args.stock_episodes or args.episodes):
            frames, crash = _stock_episode(env_id, 1000 + ep, args.max_frames, args.drivers,
                                           scaling)  # fmt: skip
            eps.append(((render,), frames, crash))
            if args.squashed:
                eps.append(((f"{env_id} squashed",), _squash(frames, size), crash))
    return eps


def _print(name: str, renders: dict) -> None:
    print(f"\n{name}\n{'render':52} {'eps':>3} {'crash':>5} {'mean':>5} {'>thr':>5} "
          f"{'AUC':>5} {'95% CI':>11} {'AP':>5} {'z':>5} {'emb':>5}  warned")  # fmt: skip
    for render, r in renders.items():
        auc = "  n/a" if r["pre_impact_auc"] is None else f"{r['pre_impact_auc']:.2f}"
        ap = "  n/a" if r["pre_impact_ap"] is None else f"{r['pre_impact_ap']:.2f}"
        ci = r["pre_impact_auc_ci95"]
        ci = "        n/a" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"
        print(f"{render:52} {r['episodes']:3d} {r['crashes']:5d} {r['risk_mean']:5.2f} "
              f"{r['above_threshold']:5.0%} {auc:>5} {ci:>11} {ap:>5} {r['colour_z_max']:5.1f} "
              f"{r['embedding_ratio_max']:5.2f}  {r['warned_episodes']}/{r['episodes']}")  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scorer", nargs="+", default=list(pretrained.names()),
                        help="NAME=DIR (or DIR, or a shipped name) per scorer; all run on the same "
                        "episodes (default: the shipped scorers)")  # fmt: skip
    parser.add_argument("--episodes", type=int, default=8, help="per sim scenario")
    parser.add_argument("--stock-episodes", type=int, default=None,
                        help="per stock env (default: --episodes)")  # fmt: skip
    parser.add_argument("--stock-envs", nargs="*", choices=STOCK, default=list(STOCK),
                        help="stock envs to run (default: all four; none: the sim only)")  # fmt: skip
    parser.add_argument("--stock-scaling", nargs="+", type=float, default=[1.0], metavar="F",
                        help="the stock viewer's scaling, as multiples of each env's default "
                        "(default: 1; the same episodes are filmed at each)")  # fmt: skip
    parser.add_argument("--drivers", choices=DRIVERS, default="matched",
                        help="one driver for every episode, or failing / careful by seed parity")  # fmt: skip
    parser.add_argument("--max-frames", type=int, default=40, help="frames per episode (4 Hz)")
    parser.add_argument("--horizon-s", type=float, default=2.0, help="pre-impact window")
    parser.add_argument("--frame-size", type=int, default=128, help="own render's side [px]")
    parser.add_argument("--squashed", action="store_true", help="also stock frames resized")
    parser.add_argument("--cache-dir", default=None,
                        help="embedding cache of scorers without frame statistics (default: "
                        ".vlaad-cache beside their training manifest)")  # fmt: skip
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    from vlaad_plugin._io import atomic_write_json
    from vlaad_plugin._version import __version__

    t0 = time.perf_counter()
    scorers = {}
    for item in args.scorer:
        name, _, path = item.rpartition("=")
        scorers[name or Path(path).name] = (path, _load_scorer(path, args.cache_dir))
    size = args.frame_size
    eps = _episodes(args, size)
    horizon = round(args.horizon_s * 4)
    result = {
        "command": "benchmarks/bench_cameras.py " + " ".join(argv or []),
        "horizon_s": args.horizon_s,
        "own_render_size": size,
        "drivers": args.drivers,
        "lapse": LAPSE if args.drivers == "matched" else None,
        "stock_envs": list(args.stock_envs),
        "stock_scaling": list(args.stock_scaling),
        "seeds": {
            "stock": [1000, 1000 + (args.stock_episodes or args.episodes) - 1],
            "sim": [SIM_SEED, SIM_SEED + args.episodes - 1],
        },
        "versions": {"vlaad_plugin": __version__, "numpy": np.__version__},
        "scorers": {},
    }
    for name, (path, scorer) in scorers.items():
        groups: dict[str, list] = {}
        for names, frames, crash in eps:
            record = _record(scorer, frames, crash)
            for render in names:
                groups.setdefault(render, []).append(record)
        renders = {r: _summary(g, scorer.threshold, horizon) for r, g in groups.items()}
        result["scorers"][name] = {
            "path": str(Path(path).resolve()),
            "threshold": scorer.threshold,
            "trained_on": scorer.frame_stats.describe(),
            "renders": renders,
        }
        _print(f"{name}: {path} (trained on {scorer.frame_stats.describe()})", renders)
    result["seconds"] = time.perf_counter() - t0
    if args.out:
        atomic_write_json(args.out, result, indent=2)
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
