"""Does the policy, or the shield's brake, ever drive the car backwards? Speeds in closed loop.

    ./run python benchmarks/probe_brake.py RUN [--always ROUTE,ROUTE] [--out F.json]

RUN is a finished `vlaad demo` run directory (TF++ stack). Its pretrained policy drives every
evaluation route (seed 0), serially, while the ego's speed is read each tick: highway-env's
kinematics let the speed go negative (`Vehicle.MIN_SPEED` is -40 m/s), so a full brake held on
a stopped car reverses it. Prints, per route, the outcome, the minimum speed and the ticks with a
negative speed. ``--always`` also drives the named evaluation routes with the shield engaged
from the first tick (a constant risk of 1), once per safe action of
`vlaad_plugin.adapters.shield.SAFE_ACTIONS` and once with the blind full brake (acceleration -1,
no env: the brake of the shield rows before it braked to a standstill). Nothing is trained and
no threshold is chosen: a diagnosis, not a row.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vlaad_plugin.adapters.shield import SAFE_ACTIONS, ShieldedAgent, brake_action
from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
from vlaad_plugin.closedloop.routes import Route
from vlaad_plugin.recipes import tfpp
from vlaad_plugin.shield import ShieldConfig

NEGATIVE_MPS = -0.05  # below this the car is moving backwards


class _Always:
    """A risk source that is always 1: the shield engages on the first tick and stays."""

    def reset(self, *args: Any, **kwargs: Any) -> None:
        pass

    def step(self, frames: Any = None) -> float:
        return 1.0


class _SpeedLog:
    """A closed-loop agent that logs the ego's speed before each of the wrapped agent's acts."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent
        self.speeds: list[float] = []

    def reset(self) -> None:
        self.agent.reset()
        self.speeds = []

    def act(self, env: Any, frame: Any) -> Any:
        self.speeds.append(float(env.unwrapped.vehicle.speed))
        return self.agent.act(env, frame)


def _blind_brake(action: Any, env: Any) -> Any:
    return brake_action(action)  # no env: acceleration -1 on every engaged tick


def _drive(agent: Any, route: Route, rollout: RolloutConfig) -> dict[str, Any]:
    log = _SpeedLog(agent)
    rec = run_episode(log, route, 0, rollout)
    return {
        "outcome": rec["outcome"],
        "ticks": rec["ticks"],
        "infractions": [i["type"] for i in rec["infractions"]],
        "route_completion": round(float(rec["route_completion"]), 2),
        "min_speed_mps": round(min(log.speeds), 3),
        "reverse_ticks": sum(v < NEGATIVE_MPS for v in log.speeds),
    }


def probe(run: Path, always: Sequence[str]) -> dict[str, Any]:
    results = json.loads((run / "results.json").read_text())
    if results.get("policy") != "tfpp":
        raise SystemExit(f"{run}: a TF++ run is expected, got policy {results.get('policy')!r}")
    rollout = RolloutConfig.from_dict(results["config"]["rollout"])
    routes = {r["name"]: Route.from_dict(r) for r in results["routes"]}
    unknown = sorted(set(always) - set(routes))
    if unknown:
        raise SystemExit(f"--always: not evaluation routes of {run}: {unknown}")
    factory = tfpp.RECIPE.agent_factory(str(run / "policies" / "pretrained"), None)
    policy = {name: _drive(factory.build(), route, rollout) for name, route in routes.items()}
    engaged = {}
    actions = {**SAFE_ACTIONS, "blind_brake": _blind_brake}
    for name in always:
        engaged[name] = {
            label: _drive(
                ShieldedAgent(factory.build(), _Always(), ShieldConfig(0.5), safe_action=act),
                routes[name],
                rollout,
            )
            for label, act in actions.items()
        }
    return {
        "run": str(run),
        "policy": policy,
        "reverse_ticks": sum(p["reverse_ticks"] for p in policy.values()),
        "ticks": sum(p["ticks"] for p in policy.values()),
        "always_engaged": engaged,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished TF++ `vlaad demo` run directory")
    parser.add_argument("--always", default="", help="comma list of evaluation route names")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    out = probe(args.run, [r for r in args.always.split(",") if r])
    text = json.dumps(out, indent=1)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
