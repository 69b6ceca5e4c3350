"""What the lookahead oracle costs: ms per call against the constant-velocity oracle, per scenario.

    ./run python benchmarks/bench_oracle.py [--ticks 60] [--seed 3] [--radius 100]

Each scenario's variant 0 is driven for ``--ticks`` control ticks by a constant throttle (0.3,
no steering). At every tick both oracles (`vlaad_plugin.sim.oracle`) score the same state, one
right after the other, so each ratio is measured side by side on a shared, noisy machine. Prints
per scenario: the median ms per call of each model, their ratio, the vehicles on the road, and
the lookahead's per-tick cost at the rate the shield calls it (every ``period_ticks`` = 5 ticks).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vlaad_plugin.pipeline.diagnosis import ORACLE_PERIOD_TICKS
from vlaad_plugin.sim import make_env
from vlaad_plugin.sim.oracle import OracleConfig, time_to_collision
from vlaad_plugin.sim.scenarios import SCENARIOS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=60)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--radius", type=float, default=OracleConfig().radius_m)
    args = parser.parse_args()
    models = {
        "constant velocity": OracleConfig(),
        "lookahead": OracleConfig(model="lookahead", radius_m=args.radius),
    }
    print(
        "| scenario | vehicles | constant velocity, ms | lookahead, ms | ratio | "
        f"lookahead per tick at period {ORACLE_PERIOD_TICKS}, ms |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name in SCENARIOS:
        env = make_env(name, variant=0, seed=args.seed, observation="none")
        env.reset(seed=args.seed)
        times: dict[str, list[float]] = {m: [] for m in models}
        vehicles = []
        for _ in range(args.ticks):
            for model, config in models.items():
                t0 = time.perf_counter()
                time_to_collision(env, config)
                times[model].append(time.perf_counter() - t0)
            vehicles.append(len(env.unwrapped.road.vehicles))
            _, _, terminated, truncated, _ = env.step(np.array([0.3, 0.0], np.float32))
            if terminated or truncated:
                break
        cv, la = (1000 * float(np.median(times[m])) for m in models)
        print(
            f"| {name} | {np.mean(vehicles):.0f} | {cv:.3f} | {la:.1f} | {la / cv:,.0f}× | "
            f"{la / ORACLE_PERIOD_TICKS:.1f} |"
        )
        env.close()


if __name__ == "__main__":
    main()
