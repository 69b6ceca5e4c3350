"""``vlaad demo --preset token``: the short RiskToken demo (untrained tiny scorer on highway-env)."""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.token import RiskToken

__all__ = ["run_token", "token_demo"]


def token_demo(seconds: float = 8.0, seed: int = 0, rates: Rates = DEFAULT_RATES) -> dict:
    """Drive highway-fast with a RiskToken; returns the risk trace and the token's counters."""
    control_hz, frame_stride = int(rates.control_hz), rates.frame_stride
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    # The [highway] extra, imported after the video driver is set.
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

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
    info: dict = {}
    for _tick in range(int(seconds * control_hz)):
        frame = None
        if _tick == 0 or token.needs_frame.any():
            frame = env.render()
            env.unwrapped.enable_auto_render = (
                False  # render() turns it on (redraws every sub-step)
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


def run_token(args: argparse.Namespace) -> int:
    """``vlaad demo --preset token``: print the trace of `token_demo`."""
    result = token_demo(seconds=args.seconds, seed=args.seed)
    risk, stats = result["risk"], result["stats"]
    print(
        f"RiskToken on highway-fast-v0: {result['control_hz']} Hz ticks, {result['frame_hz']:g} Hz "
        "frames, tiny random scorer (untrained: the values show the plumbing, not a trained risk)"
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
