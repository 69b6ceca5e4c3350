"""What the oracles cost: ms per call, side by side, per scenario.

    ./run python benchmarks/bench_oracle.py [--ticks 60] [--seed 3] [--radius 100]
    ./run python benchmarks/bench_oracle.py --brake [--ticks 60] [--seed 3]

Each scenario's variant 0 is driven for ``--ticks`` control ticks by a constant throttle (0.3,
no steering). At every tick the oracles (`vlaad_plugin.sim.oracle`) score the same state, one
right after the other, so each ratio is measured side by side on a shared, noisy machine.

Default: the lookahead against the constant-velocity oracle. Prints per scenario the median ms
per call of each, their ratio, the vehicles on the road, and the lookahead's per-tick cost at
the rate the shield calls it (every ``period_ticks`` = 5 ticks).

``--brake``: the brake filter's question of that throttle (`BRAKE_HORIZON_S`, the proposal),
with its default rules against the env's roadside rule (``roadside="closest"``) and against
braking in lane with it (``brake_steering="lane"``), and against the default with a second
way out (``escape="brake_or_cruise"``: the speed held in lane, tried only where braking fails);
the median and the 90th percentile ms per call and the ratios to the default's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vlaad_plugin.pipeline.diagnosis import ORACLE_PERIOD_TICKS
from vlaad_plugin.sim import make_env
from vlaad_plugin.sim.oracle import BRAKE_HORIZON_S, OracleConfig, time_to_collision
from vlaad_plugin.sim.scenarios import SCENARIOS

THROTTLE = np.array([0.3, 0.0], np.float32)
"""The action every scenario is driven with, and the brake filter's proposal."""


def call_ms(name: str, models: dict[str, OracleConfig], ticks: int, seed: int):
    """The ms of every call of each model over the ticks of one scenario, and the mean number
    of vehicles on its road."""
    env = make_env(name, variant=0, seed=seed, observation="none")
    env.reset(seed=seed)
    times: dict[str, list[float]] = {m: [] for m in models}
    vehicles = []
    for _ in range(ticks):
        for model, config in models.items():
            proposal = THROTTLE if config.proposal else None
            t0 = time.perf_counter()
            time_to_collision(env, config, proposal=proposal)
            times[model].append(1000 * (time.perf_counter() - t0))
        vehicles.append(len(env.unwrapped.road.vehicles))
        _, _, terminated, truncated, _ = env.step(THROTTLE)
        if terminated or truncated:
            break
    env.close()
    return {m: np.asarray(t) for m, t in times.items()}, float(np.mean(vehicles))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=60)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--radius", type=float, default=OracleConfig().radius_m)
    parser.add_argument("--brake", action="store_true", help="the brake filter's variants")
    args = parser.parse_args()
    if args.brake:
        brake = dict(model="brake", horizon_s=BRAKE_HORIZON_S, proposal=True)
        models = {
            "default": OracleConfig(**brake),
            "closest": OracleConfig(**brake, roadside="closest"),
            "lane": OracleConfig(**brake, roadside="closest", brake_steering="lane"),
            "escape": OracleConfig(**brake, escape="brake_or_cruise"),
        }
        print(
            "| scenario | vehicles | brake filter, ms | roadside by the env's rule, ms (ratio) | "
            "and braking in lane, ms (ratio) | or driving on in lane, ms (ratio) | "
            "the same, 90th percentile, ms (ratio) |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|")
    else:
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
        times, vehicles = call_ms(name, models, args.ticks, args.seed)
        ms = {m: float(np.median(t)) for m, t in times.items()}
        if args.brake:
            base, closest, lane, escape = ms.values()
            p90 = {m: float(np.percentile(times[m], 90)) for m in ("default", "escape")}
            print(
                f"| {name} | {vehicles:.0f} | {base:.2f} | {closest:.2f} ({closest / base:.1f}×) "
                f"| {lane:.2f} ({lane / base:.1f}×) | {escape:.2f} ({escape / base:.1f}×) "
                f"| {p90['escape']:.2f} ({p90['escape'] / p90['default']:.1f}×) |"
            )
        else:
            cv, la = ms.values()
            print(
                f"| {name} | {vehicles:.0f} | {cv:.3f} | {la:.1f} | {la / cv:,.0f}× | "
                f"{la / ORACLE_PERIOD_TICKS:.1f} |"
            )


if __name__ == "__main__":
    main()
