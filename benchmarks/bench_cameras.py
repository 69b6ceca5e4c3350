"""What a trained scorer's token does on stock highway-env renders vs the project's own render.

    OMP_NUM_THREADS=1 ./run python benchmarks/bench_cameras.py \
        --scorer /tmp/q_arch/scorers/vlaad_mil --episodes 8 --out cameras.json

Runs `RiskToken` causally (one 4 Hz frame per step) over episodes of stock `highway-fast-v0`,
`merge-v0`, `roundabout-v0`, `intersection-v0` (their own `render_mode="rgb_array"` frames: as-is
and squashed to the scorer's training size) and over the project's `vlaad_plugin.sim` render on
held-out seeds (degraded expert / expert, as `vlaad collect` drives). Per render: risk mean and
range, the share of ticks above the scorer's threshold, the pre-impact tick AUC (the
`--horizon-s` seconds before a crash vs every tick of crash-free episodes), whether the
foreign-frame check warned, and how far the frames sit from its thresholds (largest colour
z-score, largest window embedding score over the training maximum; `vlaad_plugin.frames`). Only the policy clock is changed in the stock envs (4 Hz, as the
scorer's frames); their rendering stays at the defaults. A scorer without recorded frame
statistics gets them measured from its training manifest first (in memory only).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np  # noqa: E402

STOCK = ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0")
SIM = ("highway", "highway-blocked", "merge", "roundabout", "intersection")
SIM_SEED = 9_000_000  # far from every collection seed (held out)


def _load_scorer(path: str):
    import torch

    from vlaad_plugin.scorer import VLAADScorer
    from vlaad_plugin.training.cache import embedding_cache, load_manifest
    from vlaad_plugin.training.frame_stats import training_frame_stats

    torch.set_num_threads(1)
    scorer = VLAADScorer.from_pretrained(path).eval()
    if scorer.frame_stats is None:
        manifest = scorer.provenance["manifest"]
        man = load_manifest(manifest)
        cache = embedding_cache(scorer, man, man.root / ".vlaad-cache", progress=False)
        scorer.frame_stats = training_frame_stats(manifest, cache)
    return scorer


def _stock_episode(env_id: str, seed: int, max_frames: int):
    """(frames (L, H, W, 3), crash frame or None) of one stock episode: uniformly random
    meta-actions on even seeds (they crash), IDLE on odd seeds (as the sim's degraded expert /
    expert)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    env = gym.make(env_id, render_mode="rgb_array")
    env.unwrapped.configure({"policy_frequency": 4, "simulation_frequency": 12})
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames, crash = [env.render()], None
    for t in range(max_frames - 1):
        action = int(rng.integers(env.action_space.n)) if seed % 2 == 0 else 1  # 1: IDLE
        _, _, terminated, truncated, info = env.step(action)
        frames.append(env.render())
        if info.get("crashed"):
            crash = t + 1
            break
        if terminated or truncated:
            break
    env.close()
    return np.stack(frames), crash


def _sim_episode(scenario: str, seed: int, max_frames: int, size: int):
    from vlaad_plugin.policies.expert import DegradedExpert, PrivilegedExpert
    from vlaad_plugin.sim.env import make_env, render_frame

    env = make_env(scenario, seed=seed, frame_size=size, observation="none", control_hz=4,
                   frame_hz=4, simulation_hz=8)  # fmt: skip
    env.reset(seed=seed)
    agent = DegradedExpert(seed=seed) if seed % 2 == 0 else PrivilegedExpert()
    agent.reset()
    frames, crash = [render_frame(env)], None
    for t in range(max_frames - 1):
        _, _, terminated, truncated, info = env.step(agent(env))
        frames.append(render_frame(env))
        if info.get("crashed"):
            crash = t + 1
            break
        if terminated or truncated:
            break
    env.close()
    return np.stack(frames), crash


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
    """(largest colour z-score over the frames, largest embedding score / training maximum over
    windows every 8 frames): how far the frames sit from the foreign-frame thresholds."""
    import torch

    from vlaad_plugin.frames import SD_FLOOR, embedding_scores, frame_moments
    from vlaad_plugin.windows import causal_window

    s = scorer.frame_stats
    means, stds = frame_moments(frames)  # (L, 3)
    z_mean = np.abs(means - s.channel_mean) / np.maximum(s.frame_mean_std, SD_FLOOR)
    z_std = np.abs(stds - s.frame_std_mean) / np.maximum(s.frame_std_std, SD_FLOOR)
    k = scorer.num_frames
    windows = np.stack([causal_window(frames[: t + 1], k) for t in range(k - 1, len(frames), 8)])
    with torch.inference_mode():
        embeds = scorer.embed_clips(windows).double().numpy()  # (M, P)
    ratio = float(embedding_scores(s, embeds).max() / s.embedding_score_max)
    return float(max(z_mean.max(), z_std.max())), ratio


def _summary(episodes, threshold: float, horizon: int) -> dict:
    from vlaad_plugin.training.metrics import roc_auc

    risk = np.concatenate([e["risk"] for e in episodes])
    pos = [e["risk"][max(0, e["crash"] - horizon) : e["crash"]] for e in episodes if e["crash"]]
    neg = [e["risk"] for e in episodes if e["crash"] is None]
    auc = None
    if pos and neg:
        scores = np.concatenate(pos + neg)
        labels = np.concatenate([np.ones(sum(map(len, pos))), np.zeros(sum(map(len, neg)))])
        auc = roc_auc(labels, scores)
    warned = [e["warning"] for e in episodes if e["warning"]]
    return {
        "episodes": len(episodes),
        "crashes": len(pos),
        "ticks": int(risk.size),
        "risk_mean": float(risk.mean()),
        "risk_min": float(risk.min()),
        "risk_max": float(risk.max()),
        "above_threshold": float((risk > threshold).mean()),
        "pre_impact_auc": auc,
        "colour_z_max": max(e["margins"][0] for e in episodes),
        "embedding_ratio_max": max(e["margins"][1] for e in episodes),
        "warned_episodes": len(warned),
        "warning": warned[0] if warned else None,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scorer", default="/tmp/q_arch/scorers/vlaad_mil")
    parser.add_argument("--episodes", type=int, default=8, help="per env / scenario")
    parser.add_argument("--max-frames", type=int, default=40, help="frames per episode (4 Hz)")
    parser.add_argument("--horizon-s", type=float, default=2.0, help="pre-impact window")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    from vlaad_plugin._version import __version__

    t0 = time.perf_counter()
    scorer = _load_scorer(args.scorer)
    size, threshold = scorer.frame_stats.frame_height, scorer.threshold
    horizon = round(args.horizon_s * 4)
    rows: dict[str, list] = {}
    # the project's render first: intersection-v0 overwrites IDM class attributes process-wide
    for scenario in SIM:
        for ep in range(args.episodes):
            frames, crash = _sim_episode(scenario, SIM_SEED + ep, args.max_frames, size)
            rows.setdefault("vlaad_plugin.sim (held-out seeds)", []).append(
                _record(scorer, frames, crash)
            )
    for env_id in STOCK:
        for ep in range(args.episodes):
            frames, crash = _stock_episode(env_id, 1000 + ep, args.max_frames)
            rows.setdefault(f"{env_id} as-is", []).append(_record(scorer, frames, crash))
            squashed = _squash(frames, size)
            rows.setdefault(f"{env_id} squashed", []).append(_record(scorer, squashed, crash))
    result = {
        "command": "benchmarks/bench_cameras.py " + " ".join(argv or []),
        "scorer": str(Path(args.scorer).resolve()),
        "threshold": threshold,
        "trained_on": scorer.frame_stats.describe(),
        "horizon_s": args.horizon_s,
        "seeds": {
            "stock": [1000, 1000 + args.episodes - 1],
            "sim": [SIM_SEED, SIM_SEED + args.episodes - 1],
        },
        "versions": {"vlaad_plugin": __version__, "numpy": np.__version__},
        "renders": {name: _summary(eps, threshold, horizon) for name, eps in rows.items()},
        "seconds": time.perf_counter() - t0,
    }
    print(f"{'render':42} {'ticks':>5} {'crash':>5} {'mean':>5} {'range':>11} {'>thr':>5} "
          f"{'AUC':>5} {'z':>5} {'emb':>5}  warned")  # fmt: skip
    for name, r in result["renders"].items():
        auc = "  n/a" if r["pre_impact_auc"] is None else f"{r['pre_impact_auc']:.2f}"
        print(f"{name:42} {r['ticks']:5d} {r['crashes']:5d} {r['risk_mean']:5.2f} "
              f"{r['risk_min']:5.2f}-{r['risk_max']:4.2f} {r['above_threshold']:5.0%} {auc:>5} "
              f"{r['colour_z_max']:5.1f} {r['embedding_ratio_max']:5.2f}  "
              f"{r['warned_episodes']}/{r['episodes']}")  # fmt: skip
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
