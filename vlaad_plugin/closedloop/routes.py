"""Evaluation routes: (held-out scenario configuration, seed) pairs — the Town 13 analogue.

A *route* is one scenario configuration (``"<scenario>/v<variant>"``, the unit of the dataset's
train/val split) reset with one seed, with a goal in the road network and a time budget
``duration_s``. Each episode plans the roads from the ego's start to the goal
(`vlaad_plugin.closedloop.progress`) and measures route completion as the progress of the ego's
projection onto them. The route is complete when the ego reaches the goal; a collision, getting
stuck or leaving the planned route (another exit, off the road) ends it early, and the time
budget running out ends it with the share driven so far (CARLA's route timeout).

**Goals, from the scenario geometry** (`ROUTE_GOALS`; each reaches the scenario's hard part):

- ``highway``: 250 m along the motorway from the start (dense traffic, lane changes; there is no
  fixed hard part, so the length is the old 12 s budget's 216 m rounded up);
- ``highway-blocked``: 330 m: past the second stalled object, which `sim.env` places 250-310 m
  ahead of the start (the first one 90-150 m; s0 + 120 + 160 k +- 30);
- ``merge``: 40 m into the road after the merge (x = 350): the ramp ends in a barrier at
  x = 310, so an ego starting on the ramp (x = 52-90) must merge to get there; the env itself
  ends the episode at x > 370;
- ``roundabout``: 40 m from the start of the planned exit lane (28 m long): through the entry,
  round the ring to the drawn exit, and 12 m onto the road beyond, past the exit's pedestrian
  crossing (~6 m);
- ``intersection``: 25 m along the planned exit road (highway-env's own arrival distance): across
  the junction by the drawn exit, past its pedestrian crossing. Any other exit does not count.

**Time budgets** (`route_duration_s`): ``ceil(TIME_SLACK * NOMINAL_LENGTH_M / reference
speed)``: `NOMINAL_LENGTH_M` is the scenario's longest plan (measured over 40 seeds of every
variant: highway 250, highway-blocked 330, merge 320 from the main-road start at x = 30, 272-297
from the ramp; roundabout 160 by the left exit of the 24 m ring, 84-148 otherwise; intersection
95, 62-95), `REFERENCE_SPEED_MPS` a traffic-flow speed below the road's free-flow speed (motorway
traffic in highway-env drives 20-30 m/s; the urban scenes ~8-10 m/s with yielding), and
`TIME_SLACK` = 1.25 lets an agent that keeps up with traffic finish, with time to yield. Budgets:
highway 18 s, highway-blocked 26 s, merge 25 s, roundabout 29 s, intersection 20 s.

Evaluation seeds: each route is driven under several *evaluation seeds* (the paper's 3 runs). The
env is reset with ``episode_seed(route.seed, eval_seed)``: seed 0 is the route's own seed, others
re-draw the traffic on the same scenario configuration (highway-env is deterministic given the
reset seed, so repeating the identical episode would add nothing). Every configuration sees the
same episodes, so the comparison stays exactly paired.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Self

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.progress import RouteGoal
from vlaad_plugin.data.manifest import read_manifest
from vlaad_plugin.sim.scenarios import get_scenario
from vlaad_plugin.strict import StrictConfig, check_float, check_int

__all__ = [
    "NOMINAL_LENGTH_M",
    "REFERENCE_SPEED_MPS",
    "ROUTE_GOALS",
    "ROUTE_SEED_BASE",
    "TIME_SLACK",
    "Route",
    "episode_seed",
    "held_out_configs",
    "interleave_scenarios",
    "make_routes",
    "parse_config_name",
    "route_duration_s",
    "save_routes",
    "load_routes",
]

ROUTE_GOALS: Mapping[str, RouteGoal] = MappingProxyType(
    {
        "highway": RouteGoal("ahead", 250.0),
        "highway-blocked": RouteGoal("ahead", 330.0),
        "merge": RouteGoal("road", 40.0, ("c", "d")),
        "roundabout": RouteGoal("exit", 40.0),
        "intersection": RouteGoal("exit", 25.0),
    }
)
NOMINAL_LENGTH_M: Mapping[str, float] = MappingProxyType(
    {
        "highway": 250.0,
        "highway-blocked": 330.0,
        "merge": 320.0,
        "roundabout": 160.0,
        "intersection": 95.0,
    }
)
REFERENCE_SPEED_MPS: Mapping[str, float] = MappingProxyType(
    {
        "highway": 18.0,
        "highway-blocked": 16.0,
        "merge": 16.0,
        "roundabout": 7.0,
        "intersection": 6.0,
    }
)
TIME_SLACK = 1.25
ROUTE_SEED_BASE = (
    9_000_000  # disjoint from `vlaad collect` seeds (< 8e6 for seed 0) and the policy data
)
_EVAL_SEED_STRIDE = 7_919


def route_duration_s(scenario: str, reference_speed: Mapping[str, float] | None = None) -> float:
    """The time budget of a scenario's routes (see the module docstring), whole seconds."""
    speeds = {**REFERENCE_SPEED_MPS, **(reference_speed or {})}
    if scenario not in speeds or scenario not in NOMINAL_LENGTH_M:
        raise ValueError(
            f"no reference speed / nominal route length for scenario {scenario!r}; known: "
            f"{sorted(NOMINAL_LENGTH_M)} (pass duration_s= for another one)"
        )
    return float(math.ceil(TIME_SLACK * NOMINAL_LENGTH_M[scenario] / speeds[scenario] - 1e-9))


def episode_seed(route_seed: int, eval_seed: int) -> int:
    """The env reset seed of one (route, evaluation seed) episode; ``eval_seed=0`` -> the route's."""
    for name, v in (("route_seed", route_seed), ("eval_seed", eval_seed)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name}: expected an int >= 0, got {v!r}")
    return int(route_seed + _EVAL_SEED_STRIDE * eval_seed) % (2**31 - 1)


@dataclass(frozen=True)
class Route(StrictConfig):
    """One evaluation route.

    Attributes:
        scenario: a ``vlaad_plugin.sim.SCENARIOS`` key.
        variant: the scenario variant (``scenario/v<variant>`` is the held-out configuration).
        seed: the route's env reset seed.
        duration_s: time budget; the route times out after it.
        goal: where the route ends (`progress.RouteGoal`); None takes the scenario's
            `ROUTE_GOALS` entry, so a route always names its goal.
    """

    scenario: str
    variant: int
    seed: int
    duration_s: float
    goal: RouteGoal | None = None

    def __post_init__(self) -> None:
        spec = get_scenario(self.scenario)
        check_int(self, "variant", minimum=0, maximum=len(spec.variants) - 1)
        check_int(self, "seed", minimum=0)
        check_float(self, "duration_s", minimum=0.0, inclusive=False)
        goal = self.goal
        if goal is None:
            if self.scenario not in ROUTE_GOALS:
                raise ValueError(f"Route.goal: no default goal for {self.scenario!r}; pass goal=")
            goal = ROUTE_GOALS[self.scenario]
        elif isinstance(goal, Mapping):
            goal = RouteGoal.from_dict(goal)
        if not isinstance(goal, RouteGoal):
            raise TypeError(f"Route.goal: expected a RouteGoal, got {type(goal).__name__}")
        object.__setattr__(self, "goal", goal)

    @property
    def config_name(self) -> str:
        """The held-out scenario configuration, ``"<scenario>/v<variant>"``."""
        return f"{self.scenario}/v{self.variant}"

    @property
    def name(self) -> str:
        """Unique route id, ``"<scenario>/v<variant>@<seed>"`` (the key of results.json)."""
        return f"{self.config_name}@{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        """The fields (the goal as a dict) and ``name``."""
        return {**super().to_dict(), "name": self.name}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Rebuild from `to_dict` (its ``name`` is derived, so it is dropped)."""
        return super().from_dict({k: v for k, v in data.items() if k != "name"})


def parse_config_name(name: str) -> tuple[str, int]:
    """``"<scenario>/v<variant>"`` -> ``(scenario, variant)``; a malformed name is an error."""
    scenario, sep, v = str(name).rpartition("/v")
    if not sep or not v.isdigit():
        raise ValueError(
            f"scenario configuration: expected '<scenario>/v<variant>' (e.g. 'merge/v3'), got {name!r}"
        )
    return scenario, int(v)


def held_out_configs(
    manifest: str | os.PathLike, splits: Sequence[str] = ("val", "test")
) -> list[str]:
    """The scenario configurations of a clip manifest's held-out splits (sorted).

    Args:
        manifest: a ``vlaad collect`` manifest (JSONL); its records carry ``scenario``
            (``"<scenario>/v<variant>"``) and ``split``.
        splits: which splits count as held out.
    """
    configs = set()
    for rec in read_manifest(manifest):
        if rec.split in splits and rec.scenario:
            configs.add(str(rec.scenario))
    if not configs:
        raise ValueError(
            f"{manifest}: no clip in splits {list(splits)} names a scenario; was it collected with "
            "scenario-based splits?"
        )
    for c in configs:
        parse_config_name(c)
    return sorted(configs)


def interleave_scenarios(configs: Iterable[str]) -> list[str]:
    """The configurations reordered round-robin over their scenarios (``highway/v0, merge/v0,
    ..., highway/v1, merge/v1, ...``), so the first ``n`` of them cover as many scenarios as
    possible: a small fine-tuning set drawn from the front must not be all one scenario."""
    groups: dict[str, list[str]] = {}
    for c in sorted(set(configs), key=parse_config_name):
        groups.setdefault(parse_config_name(c)[0], []).append(c)
    rounds = max((len(g) for g in groups.values()), default=0)
    return [g[i] for i in range(rounds) for g in groups.values() if i < len(g)]


def make_routes(
    configs: Iterable[str],
    n_routes: int,
    *,
    duration_s: float | None = None,
    seed_base: int = ROUTE_SEED_BASE,
    reference_speed: Mapping[str, float] | None = None,
) -> list[Route]:
    """``n_routes`` routes cycling over the held-out ``configs``, each with its own seed and the
    scenario's goal (`ROUTE_GOALS`).

    Args:
        configs: scenario configurations ``"<scenario>/v<variant>"``.
        n_routes: how many routes (the paper: 20).
        duration_s: time budget per route (default: the scenario's `route_duration_s`).
        seed_base: route ``k`` resets with seed ``seed_base + k``.
        reference_speed: overrides of `REFERENCE_SPEED_MPS` (for the default budgets).
    """
    configs = [parse_config_name(c) for c in configs]
    if not configs:
        raise ValueError("make_routes expected at least one scenario configuration, got none")
    if isinstance(n_routes, bool) or not isinstance(n_routes, int) or n_routes < 1:
        raise ValueError(f"n_routes: expected an int >= 1, got {n_routes!r}")
    routes = []
    for k in range(n_routes):
        scenario, variant = configs[k % len(configs)]
        if duration_s is None:
            duration = route_duration_s(scenario, reference_speed)
        else:
            duration = float(duration_s)
        routes.append(Route(scenario, variant, seed_base + k, duration))
    return routes


def save_routes(routes: Sequence[Route], path: str | os.PathLike) -> Path:
    """Write routes as JSON (atomically)."""
    return atomic_write_json(path, [r.to_dict() for r in routes], indent=2)


def load_routes(path: str | os.PathLike) -> list[Route]:
    """Read routes written by `save_routes`."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON list of routes, got {type(data).__name__}")
    return [Route.from_dict(d) for d in data]
