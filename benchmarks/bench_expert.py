"""Crash rate and km driven of the privileged expert (and optionally the degraded agent).

    ./run python benchmarks/bench_expert.py --episodes 10 --scenarios highway merge roundabout intersection

Prints one line per scenario and writes a JSON result (config, seeds, version) with --out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

__all__ = ["run_episodes", "main"]


def run_episodes(
    scenario: str,
    agent_name: str,
    episodes: int,
    *,
    seed0: int,
    variant: int | None,
    control_hz: int,
    duration_s: float | None,
    simulation_hz: int | None = None,
) -> dict:
    # Imported here, not at the top: `main` sets OMP_NUM_THREADS first (numpy reads it on import).
    import numpy as np

    from vlaad_plugin.policies.expert import DegradedExpert, PrivilegedExpert
    from vlaad_plugin.sim import get_scenario, make_env

    spec = get_scenario(scenario)
    crashes, metres, seconds, types = 0, 0.0, 0.0, {}
    t0 = time.perf_counter()
    for ep in range(episodes):
        var = variant if variant is not None else ep % len(spec.variants)
        seed = seed0 + ep
        env = make_env(
            scenario,
            seed=seed,
            variant=var,
            control_hz=control_hz,
            simulation_hz=simulation_hz or control_hz,
            observation="none",
            duration_s=duration_s,
        )
        agent = PrivilegedExpert() if agent_name == "expert" else DegradedExpert(seed=seed)
        env.reset()
        ego = env.unwrapped.vehicle
        prev = ego.position.copy()
        done = False
        while not done:
            _, _, term, trunc, info = env.step(agent(env))
            metres += float(np.linalg.norm(ego.position - prev))
            prev = ego.position.copy()
            done = term or trunc
        seconds += float(env.unwrapped.time)
        first = [e for e in env.infraction_log if not e["secondary"]]
        if first:
            crashes += 1
            types[first[0]["type"]] = types.get(first[0]["type"], 0) + 1
        env.close()
    wall = time.perf_counter() - t0
    km = metres / 1000.0
    return {
        "scenario": scenario,
        "agent": agent_name,
        "episodes": episodes,
        "crashes": crashes,
        "crash_rate": crashes / episodes,
        "km": round(km, 3),
        "collisions_per_km": round(crashes / km, 3) if km > 0 else None,
        "sim_s": round(seconds, 1),
        "wall_s": round(wall, 1),
        "types": types,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--scenarios",
        nargs="+",
        default=["highway", "highway-blocked", "merge", "roundabout", "intersection"],
    )
    p.add_argument("--agent", choices=["expert", "degraded"], default="expert")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--variant", type=int, default=None, help="default: cycle through variants")
    p.add_argument("--control-hz", type=int, default=20)
    p.add_argument("--simulation-hz", type=int, default=None, help="default: = --control-hz")
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from vlaad_plugin._version import __version__

    rows = []
    for sc in args.scenarios:
        r = run_episodes(
            sc,
            args.agent,
            args.episodes,
            seed0=args.seed,
            variant=args.variant,
            control_hz=args.control_hz,
            duration_s=args.duration_s,
            simulation_hz=args.simulation_hz,
        )
        rows.append(r)
        print(
            f"{sc:16s} {args.agent}: crash rate {r['crash_rate']:.2f} ({r['crashes']}/{r['episodes']}), "
            f"{r['km']:.2f} km, {r['collisions_per_km']} col/km, types {r['types']}, "
            f"sim {r['sim_s']} s in {r['wall_s']} s wall",
            flush=True,
        )
    if args.out:
        payload = {"config": vars(args), "version": __version__, "results": rows}
        tmp = args.out + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(payload, fh, indent=2)
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
