"""The simulator's fast paths against highway-env's stock code, side by side on the same episodes.

    OMP_NUM_THREADS=1 ./run python benchmarks/bench_sim_speed.py --episodes 4 --ticks 200

Each episode of each scenario (variant 3, the demo's held-out configurations) is driven twice
from the same seed with the same actions: once with highway-env's stock frame drawing
(`EnvViewer.display`), closest-lane search (`RoadNetwork.get_closest_lane_index`) and collision
pairs (every pair), once with ours (`vlaad_plugin.sim.road_drawing`, `.lane_search`, `.actors.
collision_candidates`). The two runs alternate per episode so that a noisy machine slows both
alike. Per scenario it prints ms per tick of drawing (128 px frame), stepping and both, the ratio
stock / ours, and whether every frame and the ego's path were identical (they must be).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np  # noqa: E402
from highway_env.envs.common.graphics import EnvViewer  # noqa: E402
from highway_env.road.road import RoadNetwork  # noqa: E402

from vlaad_plugin.sim import actors, make_env, road_drawing  # noqa: E402

SCENARIOS = ("highway", "highway-blocked", "merge", "roundabout", "intersection")


def drive(scenario: str, seed: int, ticks: int, frame_size: int, stock: bool):
    """One episode; returns (frames, ego positions, draw seconds, step seconds)."""
    candidates = actors.collision_candidates
    if stock:
        actors.collision_candidates = lambda road, dt: actors.collision_pairs(road)  # stock
    try:
        env = make_env(scenario, variant=3, frame_size=frame_size, observation="none")
        env.reset(seed=seed)
        u = env.unwrapped
        if stock:
            u.road.network.__class__ = RoadNetwork
        viewer = EnvViewer(u)
        rng = np.random.default_rng(seed)
        frames, path, t_draw, t_step = [], [], 0.0, 0.0
        for _ in range(ticks):
            t0 = time.perf_counter()
            viewer.observer_vehicle = u.vehicle
            viewer.display() if stock else road_drawing.display(viewer)
            frames.append(viewer.get_image())
            t1 = time.perf_counter()
            action = np.array([rng.uniform(-0.2, 0.5), rng.uniform(-0.05, 0.05)], np.float32)
            _, _, terminated, truncated, _ = env.step(action)
            t2 = time.perf_counter()
            t_draw, t_step = t_draw + t1 - t0, t_step + t2 - t1
            path.append(np.array(u.vehicle.position))
            if terminated or truncated:
                break
        env.close()
        return frames, path, t_draw, t_step
    finally:
        actors.collision_candidates = candidates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--frame-size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=9_000_000)
    args = parser.parse_args()
    print(f"{args.episodes} episodes x <= {args.ticks} ticks per scenario, {args.frame_size} px")
    print(
        "| scenario | ticks | draw ms stock / ours | step ms stock / ours | tick ratio | identical |"
    )
    print("|---|---:|---:|---:|---:|---|")
    total = {"stock": 0.0, "ours": 0.0}
    for scenario in SCENARIOS:
        acc = {"stock": [0.0, 0.0], "ours": [0.0, 0.0]}
        n, same = 0, True
        for e in range(args.episodes):
            runs = {}
            for mode in ("stock", "ours") if e % 2 == 0 else ("ours", "stock"):
                frames, path, t_draw, t_step = drive(
                    scenario, args.seed + e, args.ticks, args.frame_size, mode == "stock"
                )
                runs[mode] = (frames, path)
                acc[mode][0] += t_draw
                acc[mode][1] += t_step
            (fa, pa), (fb, pb) = runs["stock"], runs["ours"]
            same &= len(fa) == len(fb) and all(
                np.array_equal(a, b) for a, b in zip(fa, fb, strict=True)
            )
            same &= len(pa) == len(pb) and all(
                np.array_equal(a, b) for a, b in zip(pa, pb, strict=True)
            )
            n += len(fa)
        ms = {m: [1e3 * t / n for t in acc[m]] for m in acc}
        for m in total:
            total[m] += sum(acc[m])
        ratio = sum(ms["stock"]) / sum(ms["ours"])
        print(
            f"| {scenario} | {n} | {ms['stock'][0]:.2f} / {ms['ours'][0]:.2f} | "
            f"{ms['stock'][1]:.2f} / {ms['ours'][1]:.2f} | {ratio:.2f}x | "
            f"{'yes' if same else 'NO'} |"
        )
    print(f"all scenarios: draw + step {total['stock']:.1f} s stock, {total['ours']:.1f} s ours, "
          f"{total['stock'] / total['ours']:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
