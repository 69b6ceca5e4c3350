"""The oracle risk: a privileged, causal collision risk read off the simulator's current state.

A diagnosis tool, never an input of a deployed agent: it reads positions, headings, speeds and
sizes of every actor (vehicles, obstacles, pedestrians) *now*, and nothing later. It bounds what a
perfect scorer could give a policy under a recipe (the ``finetune_oracle`` and
``baseline_oracle_shield`` rows).

**The mapping.** Every actor is extrapolated at its current velocity (constant velocity, current
heading), the ego along its own heading at its speed. The time to collision ``ttc`` is the first
time in ``[0, horizon_s]`` at which the ego's box and the actor's box overlap: in the ego frame
(x forward, y left) the actor's box is enlarged to its axis-aligned bounding box, and the
relative motion along each axis is linear, so the overlap times are the intersection of two
intervals (exact for that box model, no sampling). The risk is::

    risk = clip(1 - ttc / horizon_s, 0, 1)      # horizon_s = 3 s by default

so an overlap now gives 1, a collision ``horizon_s`` or more away (or none) gives 0, and the
risk rises linearly as the predicted contact approaches. The ego's steering, the road's curvature
and the actors' reactions are ignored: the oracle answers "what if everybody kept going?".

`OracleToken` puts it behind the `RiskToken` surface the agents call (``reset()``,
``step(frame) -> float``, ``ready``, ``stats``); since agents hand their token frames, not the
env, the token reads the env it was last `OracleToken.bind`-ed to (the shield and the oracle
rows bind it every tick before the agent acts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaad_plugin.strict import StrictConfig, check_float

__all__ = ["DEFAULT_HORIZON_S", "OracleConfig", "OracleToken", "oracle_risk", "time_to_collision"]


DEFAULT_HORIZON_S = 3.0
"""The oracle's horizon, and "a collision within the horizon" of the shield's threshold labels
and false interventions (`vlaad_plugin.closedloop.shield_metrics`)."""


@dataclass(frozen=True)
class OracleConfig(StrictConfig):
    """How the oracle maps the current state to a risk.

    Attributes:
        horizon_s: a predicted contact this far ahead or further gives risk 0 (seconds).
        margin_m: clearance added around both boxes on each axis (metres).
    """

    horizon_s: float = DEFAULT_HORIZON_S
    margin_m: float = 0.0

    def __post_init__(self) -> None:
        check_float(self, "horizon_s", minimum=0.0, inclusive=False)
        check_float(self, "margin_m", minimum=0.0)


def _actors(u: Any, ego: Any) -> list[Any]:
    return [a for a in list(u.road.vehicles) + list(u.road.objects) if a is not ego]


def _state_arrays(ego: Any, actors: list[Any]) -> tuple[np.ndarray, ...]:
    """Each actor's position, velocity (ego frame: x forward, y left) and half-extents."""
    c, s = math.cos(float(ego.heading)), math.sin(float(ego.heading))
    pos = np.array([a.position for a in actors], dtype=np.float64)  # (N, 2) world
    heading = np.array([float(a.heading) for a in actors])  # (N,)
    speed = np.array([float(a.speed) for a in actors])  # (N,)
    length = np.array([float(a.LENGTH) for a in actors])
    width = np.array([float(a.WIDTH) for a in actors])
    d = pos - np.asarray(ego.position, dtype=np.float64)  # (N, 2)
    # The rotation of `vlaad_plugin.sim.env.ego_frame` (y flipped: highway-env's y points right).
    p = np.stack([d[:, 0] * c + d[:, 1] * s, d[:, 0] * s - d[:, 1] * c], axis=1)  # (N, 2)
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    v = np.stack([vx * c + vy * s, vx * s - vy * c], axis=1)  # (N, 2)
    v[:, 0] -= float(ego.speed)  # relative to the ego
    rel = heading - float(ego.heading)
    ac, as_ = np.abs(np.cos(rel)), np.abs(np.sin(rel))
    half = np.stack([ac * length / 2 + as_ * width / 2, as_ * length / 2 + ac * width / 2], 1)
    return p, v, half


def _axis_window(p: np.ndarray, v: np.ndarray, bound: np.ndarray) -> tuple[np.ndarray, ...]:
    """Times ``t`` with ``|p + v t| < bound`` as ``(lo, hi)`` (empty: lo > hi), per actor."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-bound - p) / v, (bound - p) / v
    moving = v != 0.0
    inside = np.abs(p) < bound
    lo = np.where(moving, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf))
    hi = np.where(moving, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf))
    return lo, hi


def time_to_collision(env: Any, config: OracleConfig | None = None, vehicle: Any = None) -> float:
    """Seconds until the ego's box first overlaps an actor's under constant velocities.

    Args:
        env: a `vlaad_plugin.sim.make_env` env (or its unwrapped highway-env env).
        config: the horizon and margin (default `OracleConfig()`).
        vehicle: whose time to collision (default: the env's ego, ``unwrapped.vehicle``; any
            other controlled vehicle of a multi-agent env).

    Returns:
        The time to collision in ``[0, horizon_s]``, or ``inf`` when no contact is predicted
        within the horizon. Reads only the current state (the env is not stepped or copied).
    """
    config = config or OracleConfig()
    u = env.unwrapped if hasattr(env, "unwrapped") else env
    ego = u.vehicle if vehicle is None else vehicle
    actors = _actors(u, ego)
    if not actors:
        return math.inf
    p, v, half = _state_arrays(ego, actors)
    bound_x = float(ego.LENGTH) / 2 + half[:, 0] + config.margin_m
    bound_y = float(ego.WIDTH) / 2 + half[:, 1] + config.margin_m
    lo_x, hi_x = _axis_window(p[:, 0], v[:, 0], bound_x)
    lo_y, hi_y = _axis_window(p[:, 1], v[:, 1], bound_y)
    start = np.maximum(np.maximum(lo_x, lo_y), 0.0)  # (N,) first overlap from now on
    end = np.minimum(np.minimum(hi_x, hi_y), config.horizon_s)
    hits = start[start <= end]
    return float(hits.min()) if hits.size else math.inf


def oracle_risk(env: Any, config: OracleConfig | None = None, vehicle: Any = None) -> float:
    """``clip(1 - ttc / horizon_s, 0, 1)`` of `time_to_collision` (see the module docstring)."""
    config = config or OracleConfig()
    ttc = time_to_collision(env, config, vehicle)
    if math.isinf(ttc):
        return 0.0
    return float(min(1.0, max(0.0, 1.0 - ttc / config.horizon_s)))


class OracleToken:
    """`oracle_risk` behind the `RiskToken` surface agents call (one stream).

    Args:
        config: the oracle's horizon and margin.

    ``bind(env)`` before the agent acts each tick (the agent hands ``step`` a frame, which the
    oracle ignores); ``step`` returns the bound env's current `oracle_risk`.
    """

    def __init__(self, config: OracleConfig | None = None) -> None:
        self.config = config or OracleConfig()
        self.env: Any = None
        self._stats = {"ticks": 0}

    def bind(self, env: Any) -> OracleToken:
        """Read the risk from ``env`` from now on (returns self)."""
        self.env = env
        return self

    def reset(self, streams: Any = None) -> None:
        """A new episode: nothing to forget (the oracle keeps no history)."""

    @property
    def ready(self) -> bool:
        """Always ready: the oracle needs no warm-up frames."""
        return True

    @property
    def stats(self) -> dict[str, int]:
        """``ticks``: ``step`` calls since construction."""
        return dict(self._stats)

    def step(self, frames: Any = None) -> float:
        """This tick's oracle risk of the bound env (``frames`` is ignored)."""
        if self.env is None:
            raise RuntimeError(
                "OracleToken.step: no env bound; call bind(env) before the agent acts"
            )
        self._stats["ticks"] += 1
        return oracle_risk(self.env, self.config)

    def __repr__(self) -> str:
        return (
            f"OracleToken(horizon_s={self.config.horizon_s:g}, margin_m={self.config.margin_m:g})"
        )
