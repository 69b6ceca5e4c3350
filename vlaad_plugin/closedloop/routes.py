"""Evaluation routes: (held-out scenario configuration, seed) pairs — the Town 13 analogue.

A *route* is one scenario configuration (``"<scenario>/v<variant>"``, the unit of the dataset's
train/val split) reset with one seed, with a time budget ``duration_s`` and a length ``length_m``
to complete. It is complete when the ego has driven ``length_m`` metres (or reached its goal, e.g.
an intersection exit); a collision or getting stuck ends it early, and the time budget running out
ends it with the share driven so far (CARLA's route timeout).

``length_m = reference_speed(scenario) * duration_s``: `REFERENCE_SPEED_MPS` is a traffic-flow
speed below the road's free-flow speed (motorway traffic in highway-env drives 20-30 m/s; the
urban scenes ~8-10 m/s with yielding), so an agent that keeps up with traffic completes the
route, and one that stalls or crawls does not.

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
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

__all__ = [
    "REFERENCE_SPEED_MPS",
    "ROUTE_SEED_BASE",
    "Route",
    "episode_seed",
    "held_out_configs",
    "interleave_scenarios",
    "make_routes",
    "parse_config_name",
    "save_routes",
    "load_routes",
]

REFERENCE_SPEED_MPS = MappingProxyType(
    {
        "highway": 18.0,
        "highway-blocked": 16.0,
        "merge": 16.0,
        "roundabout": 7.0,
        "intersection": 6.0,
    }
)
ROUTE_SEED_BASE = (
    9_000_000  # disjoint from `vlaad collect` seeds (< 8e6 for seed 0) and the policy data
)
_EVAL_SEED_STRIDE = 7_919


def episode_seed(route_seed: int, eval_seed: int) -> int:
    """The env reset seed of one (route, evaluation seed) episode; ``eval_seed=0`` -> the route's."""
    for name, v in (("route_seed", route_seed), ("eval_seed", eval_seed)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name}: expected an int >= 0, got {v!r}")
    return int(route_seed + _EVAL_SEED_STRIDE * eval_seed) % (2**31 - 1)


@dataclass(frozen=True)
class Route:
    """One evaluation route.

    Attributes:
        scenario: a ``vlaad_plugin.sim.SCENARIOS`` key.
        variant: the scenario variant (``scenario/v<variant>`` is the held-out configuration).
        seed: the route's env reset seed.
        duration_s: time budget; the route times out after it.
        length_m: metres to drive to complete the route.
    """

    scenario: str
    variant: int
    seed: int
    duration_s: float
    length_m: float

    def __post_init__(self) -> None:
        from vlaad_plugin.sim.scenarios import get_scenario

        spec = get_scenario(self.scenario)
        if isinstance(self.variant, bool) or not isinstance(self.variant, int):
            raise TypeError(f"Route.variant: expected an int, got {type(self.variant).__name__}")
        if not 0 <= self.variant < len(spec.variants):
            raise ValueError(
                f"Route.variant: expected in [0, {len(spec.variants) - 1}] for {self.scenario!r}, "
                f"got {self.variant}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"Route.seed: expected an int >= 0, got {self.seed!r}")
        for name in ("duration_s", "length_m"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (math.isfinite(v) and v > 0)
            ):
                raise ValueError(f"Route.{name}: expected a finite number > 0, got {v!r}")

    @property
    def config_name(self) -> str:
        """The held-out scenario configuration, ``"<scenario>/v<variant>"``."""
        return f"{self.scenario}/v{self.variant}"

    @property
    def name(self) -> str:
        """Unique route id, ``"<scenario>/v<variant>@<seed>"`` (the key of results.json)."""
        return f"{self.config_name}@{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "name": self.name}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Route:
        known = {f.name for f in fields(cls)}
        data = {k: v for k, v in data.items() if k != "name"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"Route got unknown keys {unknown}; valid keys: {sorted(known)}")
        return cls(**data)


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
    from vlaad_plugin.data.manifest import read_manifest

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
    reference_speed: dict[str, float] | None = None,
) -> list[Route]:
    """``n_routes`` routes cycling over the held-out ``configs``, each with its own seed.

    Args:
        configs: scenario configurations ``"<scenario>/v<variant>"``.
        n_routes: how many routes (the paper: 20).
        duration_s: time budget per route (default: the scenario's episode duration).
        seed_base: route ``k`` resets with seed ``seed_base + k``.
        reference_speed: overrides of `REFERENCE_SPEED_MPS`.
    """
    from vlaad_plugin.sim.scenarios import get_scenario

    configs = [parse_config_name(c) for c in configs]
    if not configs:
        raise ValueError("make_routes expected at least one scenario configuration, got none")
    if isinstance(n_routes, bool) or not isinstance(n_routes, int) or n_routes < 1:
        raise ValueError(f"n_routes: expected an int >= 1, got {n_routes!r}")
    speeds = {**REFERENCE_SPEED_MPS, **(reference_speed or {})}
    routes = []
    for k in range(n_routes):
        scenario, variant = configs[k % len(configs)]
        spec = get_scenario(scenario)
        duration = float(duration_s if duration_s is not None else spec.duration_s)
        if scenario not in speeds:
            raise ValueError(f"no reference speed for scenario {scenario!r}; pass reference_speed=")
        routes.append(
            Route(scenario, variant, seed_base + k, duration, round(speeds[scenario] * duration, 3))
        )
    return routes


def save_routes(routes: Sequence[Route], path: str | os.PathLike) -> Path:
    """Write routes as JSON (atomically)."""
    from vlaad_plugin._io import atomic_write_json

    return atomic_write_json(path, [r.to_dict() for r in routes], indent=2)


def load_routes(path: str | os.PathLike) -> list[Route]:
    data = json.loads(Path(path).read_text())
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON list of routes, got {type(data).__name__}")
    return [Route.from_dict(d) for d in data]
