"""`vlaad demo`: the main job.

For now a short RiskToken demo: drive highway-env (offscreen) at 20 Hz control ticks, feed a 4 Hz
frame stream to a RiskToken over a randomly initialised tiny scorer, and print risk over time with
the token's counters. (The closed-loop comparison replaces this as the default preset.)
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

__all__ = ["add_arguments", "run", "token_demo"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="token", choices=["token"], help="what to run")
    parser.add_argument("--seconds", type=float, default=8.0, help="simulated seconds to drive")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="unused by the token preset")


def token_demo(
    seconds: float = 8.0, seed: int = 0, control_hz: int = 20, frame_stride: int = 5
) -> dict:
    """Drive highway-fast with a RiskToken; returns the risk trace and the token's counters."""
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    from . import RiskToken, ScorerConfig, VLAADScorer

    env = gym.make(
        "highway-fast-v0",
        render_mode="rgb_array",
        config={
            "policy_frequency": control_hz,
            "simulation_frequency": control_hz,
            "screen_width": 128,
            "screen_height": 128,
            "scaling": 3.0,
            "duration": seconds,
        },
    )
    token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=seed), frame_stride=frame_stride)
    env.reset(seed=seed)
    trace, start = [], time.perf_counter()
    for tick in range(int(seconds * control_hz)):
        frame = None
        if tick == 0 or token.needs_frame.any():
            frame = env.render()
            env.unwrapped.enable_auto_render = (
                False  # render() turns it on; it would redraw every sub-step
            )
            if frame.min() == frame.max():
                raise RuntimeError(
                    "highway-env rendered a constant frame: is SDL_VIDEODRIVER=dummy set?"
                )
        trace.append(token.step(frame))
        _, _, terminated, truncated, info = env.step(1)  # IDLE: keep lane and speed
        if terminated or truncated:
            break
    env.close()
    return {
        "risk": np.asarray(trace),
        "stats": token.stats,
        "seconds": time.perf_counter() - start,
        "control_hz": control_hz,
        "frame_hz": control_hz / frame_stride,
        "crashed": bool(info.get("crashed")),
    }


def run(args: argparse.Namespace) -> int:
    result = token_demo(seconds=args.seconds, seed=args.seed)
    risk, stats = result["risk"], result["stats"]
    print(
        f"RiskToken on highway-fast-v0: {result['control_hz']} Hz ticks, {result['frame_hz']:g} Hz frames, "
        "tiny random scorer (untrained: the values show the plumbing, not a trained risk)"
    )
    for tick in range(0, len(risk), result["control_hz"] // 2):
        bar = "#" * int(round(40 * float(risk[tick])))
        print(f"  t={tick / result['control_hz']:5.2f}s  risk={risk[tick]:.3f}  {bar}")
    print(
        f"ticks={stats['ticks']} backbone_calls={stats['backbone_calls']} "
        f"frames_preprocessed={stats['frames_preprocessed']} crashed={result['crashed']} "
        f"wall={result['seconds']:.1f}s"
    )
    return 0
