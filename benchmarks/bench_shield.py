"""The oracle shield on a non-learned agent: a first look at what a zero-training shield buys.

    ./run python benchmarks/bench_shield.py constant 10    # keep throttle 0.3, drive straight
    ./run python benchmarks/bench_shield.py expert 10      # the privileged expert

The shield's threshold is chosen on calibration routes (route seed base 9,500,000: the same
scenario configurations, other seeds) by Youden's J of "collision within 3 s" over the oracle's
per-tick risk, then the agent and the agent + oracle shield drive the evaluation routes
(`ROUTE_SEED_BASE`), one seed each, serially. Prints a JSON summary: DS, Col/km, km, RC, IS per
row, collisions, the calibration, and the shield's intervention and false-intervention counts.
"""

from __future__ import annotations

import argparse
import json
import time

from vlaad_plugin.adapters.shield import ShieldAgentFactory, TraceAgentFactory
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.rollout import (
    ConstantAgentFactory,
    ExpertAgentFactory,
    RolloutConfig,
    evaluate,
)
from vlaad_plugin.closedloop.routes import make_routes
from vlaad_plugin.closedloop.shield_metrics import (
    calibrate_thresholds,
    horizon_ticks,
    intervention_summary,
)
from vlaad_plugin.executors import SerialExecutor
from vlaad_plugin.shield import ShieldConfig

CONFIGS = ["highway/v0", "highway-blocked/v0", "merge/v0", "roundabout/v0", "intersection/v0"]
CALIBRATION_SEED_BASE = 9_500_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("agent", choices=["constant", "expert"])
    parser.add_argument("routes", type=int, help="routes over the five configurations")
    args = parser.parse_args()
    agent = ConstantAgentFactory((0.3, 0.0)) if args.agent == "constant" else ExpertAgentFactory()
    cfg = RolloutConfig(frame_size=64)
    ex = SerialExecutor()
    horizon = horizon_ticks(cfg.control_hz)
    t0 = time.time()
    cal_routes = make_routes(CONFIGS, args.routes, seed_base=CALIBRATION_SEED_BASE)
    cal = evaluate(
        {"cal": TraceAgentFactory(agent, None, True)},
        cal_routes,
        [0],
        cfg,
        executor=ex,
        progress=False,
    )["cal"]
    thr = calibrate_thresholds(cal, ["oracle"], horizon)["oracle"]
    shielded = ShieldAgentFactory(agent, "oracle", ShieldConfig(threshold=thr["threshold"] or 0.5))
    rows = evaluate(
        {"agent": agent, "agent_oracle_shield": shielded},
        make_routes(CONFIGS, args.routes),
        [0],
        cfg,
        executor=ex,
        progress=False,
    )
    metrics = ("ds", "col_per_km", "km", "rc", "is")
    out = {
        "agent": args.agent,
        "calibration": thr,
        "calibration_collisions": sum(r["outcome"] == "collision" for r in cal),
        "summary": {k: {m: aggregate(v)[m] for m in metrics} for k, v in rows.items()},
        "collisions": {k: sum(r["outcome"] == "collision" for r in v) for k, v in rows.items()},
        "shield": intervention_summary(rows["agent_oracle_shield"], rows["agent"], horizon),
        "seconds": time.time() - t0,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
