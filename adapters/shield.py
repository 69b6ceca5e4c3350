"""The risk shield for closed-loop agents: brake while the risk is high, zero training.

One API over the three stacks' action conventions, each module beside its adapter so an extra is
imported only by its own stack:

- here: any agent of the closed-loop protocol (``reset()`` / ``act(env, frame) -> (2,)``
  ``[acceleration, steering]``): the TF++ agent, and the SB3 / LeRobot closed-loop agents of
  `vlaad_plugin.recipes` (they share that action convention). Safe actions (`SAFE_ACTIONS`):
  `brake_action` (full braking to a standstill, never reversing; the agent's steering kept; the
  default), `recover_action` (the same brake, steering back onto the route: for road
  departures, which braking alone does not undo), `follow_action` (a fallback a car has: adaptive
  cruise on what a forward sensor sees, holding the speed and braking for the nearest object in
  the ego's corridor, steering along the route) and `expert_action` (a fallback controller takes
  the tick: the privileged expert, Simplex-style; it reads the simulator state).
- `vlaad_plugin.adapters.sb3.shield`: SB3 policies (``predict``) and VecEnvs, one `RiskShield` per
  env; safe action: highway-env's ``SLOWER`` meta-action (discrete), full braking (continuous).
- `vlaad_plugin.adapters.lerobot.shield`: LeRobot policies (``select_action``); safe action: a
  brake of the post-processed action.

The decision is `vlaad_plugin.shield.RiskShield`'s (threshold, hysteresis, minimum hold); below the
threshold the agent's action passes through untouched (the same object). The risk source is a
`RiskToken` (``step(frame)``) or an env-bound one (``bind(env)`` then ``step``: the oracle,
`vlaad_plugin.sim.oracle.OracleToken`, and the placebo, `vlaad_plugin.placebo.PlaceboToken`).
The agent acts first each tick; a source with ``propose(action)`` is handed that action before
it is stepped, so it can judge the proposal itself (the brake oracle: a safety filter that
engages only when the agent's action leaves no room to brake).

Example (TF++; any closed-loop agent the same way)::

    agent = ShieldedAgent(TFPPRouteAgent(TFPPAgent(policy)), RiskToken.from_pretrained(d),
                          ShieldConfig(threshold=0.4))
    run_episode(agent, route)            # agent.episode: ticks, interventions, intervals
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.shield import RiskShield, ShieldConfig
from vlaad_plugin.token import RiskToken

__all__ = [
    "RISK_SOURCES",
    "SAFE_ACTIONS",
    "ShieldAgentFactory",
    "ShieldedAgent",
    "ShieldedRisk",
    "TraceAgentFactory",
    "TracedAgent",
    "brake_action",
    "expert_action",
    "follow_action",
    "lead_gap",
    "make_shield",
    "recover_action",
    "stop_acceleration",
]

RISK_SOURCES = ("token", "oracle")
"""What a `ShieldAgentFactory` feeds the shield: the VLAAD token of a scorer, or the oracle."""


def make_shield(config: ShieldConfig | RiskShield | None = None) -> RiskShield:
    """A `RiskShield` from a config (None: `ShieldConfig()`), or the shield itself."""
    if isinstance(config, RiskShield):
        return config
    if config is None:
        config = ShieldConfig()
    if not isinstance(config, ShieldConfig):
        raise TypeError(
            f"expected a ShieldConfig or a RiskShield, got {type(config).__name__}; build one with "
            "ShieldConfig(threshold=...)"
        )
    return RiskShield(config=config)


def brake_action(action: Any, env: Any = None) -> np.ndarray:
    """``[acceleration, steering, ...]`` -> a float32 copy that brakes, the steering kept.

    With ``env`` (the closed-loop agents pass it), the brake stops the car and holds it at
    standstill: highway-env's kinematics let the speed go negative (`Vehicle.MIN_SPEED` is
    -40 m/s), so a full brake held on a stopped car drives it *backwards*. The acceleration is
    then the one that brings the speed to 0 within this control tick, at most full braking
    (`stop_acceleration`). Without ``env``: acceleration -1 (full braking; a pure function of the
    action).
    """
    out = np.array(action, dtype=np.float32, copy=True)
    if out.ndim == 0 or out.shape[-1] < 1:
        raise ValueError(f"expected an [acceleration, steering] action, got shape {out.shape}")
    out[..., 0] = -1.0 if env is None else stop_acceleration(env)
    return out


def stop_acceleration(env: Any) -> float:
    """The normalised ``ContinuousAction`` acceleration in [-1, 1] that brings the ego of a
    highway-env ``env`` to a standstill as fast as it can without reversing: full braking above
    the speed one control tick of it removes, then exactly that speed (a reversing car is
    brought back to 0 the same way)."""
    u = env.unwrapped
    config = getattr(u, "config", {}) or {}
    period = 1.0 / float(config.get("policy_frequency", 1))  # the action is held this long [s]
    return float(np.clip(-float(u.vehicle.speed) / (_acceleration_scale(env) * period), -1, 1))


def _acceleration_scale(env: Any) -> float:
    """m/s^2 at normalised acceleration 1 (``ContinuousAction``'s ``acceleration_range``)."""
    config = getattr(env.unwrapped, "config", {}) or {}
    return float(np.max(np.abs(config.get("action", {}).get("acceleration_range", (-5.0, 5.0)))))


def recover_action(action: Any, env: Any) -> np.ndarray:
    """Full braking and steering back onto the route: for the departures braking cannot undo.

    The steering is the TF++-style controller's pure pursuit towards the route's target point
    (`vlaad_plugin.sim.navigation.route_target_point`, 20 m ahead on the lane centre along the
    route): the navigation input the agent itself is given, nothing the policy lacks. Without
    a lateral correction a braking car keeps its heading, so a car leaving the road still leaves
    it, only slower.

    Returns:
        (2,) float32 ``[-1, steering]`` in [-1, 1] (highway-env ``ContinuousAction``).
    """
    out = _checked_pair(action, "recover_action")
    out[0] = stop_acceleration(env)
    out[1] = _route_steering(env)
    return out


def _checked_pair(action: Any, name: str) -> np.ndarray:
    """A float32 copy of a (2,) ``[acceleration, steering]`` action (``ValueError`` otherwise)."""
    out = np.array(action, dtype=np.float32, copy=True)
    if out.shape != (2,):
        raise ValueError(f"{name} expects a (2,) [acceleration, steering] action, got {out.shape}")
    return out


def _route_steering(env: Any) -> float:
    """The TF++-style controller's pure-pursuit steering towards the route's target point."""
    # Local: the simulator room needs the [highway] extra; the shield itself does not.
    from vlaad_plugin.policies.controller import WaypointController
    from vlaad_plugin.sim.navigation import route_target_point

    controller = WaypointController()
    c = controller.config
    target = route_target_point(env)[None].astype(np.float64)  # (1, 2) ego frame, y left
    angle = controller.steering_angle(target, float(env.unwrapped.vehicle.speed))
    return float(np.clip(c.steering_sign * angle / c.max_steering, -1.0, 1.0))


FOLLOW_RANGE_M = 60.0
"""How far `lead_gap`'s forward sensor sees (bumper to bumper, metres)."""
FOLLOW_HALF_WIDTH_M = 2.0
"""Half the width of the corridor it watches (half a 4 m lane), to which an object's half-width
is added."""
_IDM_ACC_MAX = 3.0  # m/s^2, highway-env's IDMVehicle.COMFORT_ACC_MAX
_IDM_DECEL = 5.0  # m/s^2, -IDMVehicle.COMFORT_ACC_MIN
_IDM_GAP_M = 5.0  # m, the standstill gap (IDMVehicle.DISTANCE_WANTED less a car length)
_IDM_TIME_S = 1.5  # s, IDMVehicle.TIME_WANTED


def lead_gap(
    env: Any, *, range_m: float = FOLLOW_RANGE_M, half_width_m: float = FOLLOW_HALF_WIDTH_M
) -> tuple[float, float] | None:
    """What a forward radar measures: the gap to the nearest object ahead in the ego's corridor.

    The corridor is the strip straight ahead of the ego along its heading, ``half_width_m`` (plus
    the object's half-width) to either side, up to ``range_m`` from the ego's front bumper to the
    object's rear one; vehicles, pedestrians and obstacles alike. Nothing else of the scene is read
    (no lanes, routes or other actors' plans).

    Returns:
        ``(gap_m, closing_mps)``: the bumper gap (>= 0) and the ego's speed less the object's speed
        along the ego's heading; None when the corridor is empty.
    """
    from vlaad_plugin.sim.env import ego_frame  # local: the simulator room needs [highway]

    u = env.unwrapped
    ego = u.vehicle
    actors = [a for a in list(u.road.vehicles) + list(u.road.objects) if a is not ego]
    if not actors:
        return None
    at = ego_frame(ego.position, float(ego.heading), [a.position for a in actors])  # (N, 2)
    half_length = np.array([float(a.LENGTH) for a in actors]) / 2.0  # (N,)
    half_width = np.array([float(a.WIDTH) for a in actors]) / 2.0  # (N,)
    gap = at[:, 0] - half_length - float(ego.LENGTH) / 2.0  # (N,) front bumper to rear bumper
    seen = (at[:, 0] > 0.0) & (gap <= range_m) & (np.abs(at[:, 1]) <= half_width_m + half_width)
    if not seen.any():
        return None
    i = int(np.argmin(np.where(seen, gap, np.inf)))
    lead = actors[i]
    along = float(getattr(lead, "speed", 0.0)) * np.cos(float(lead.heading) - float(ego.heading))
    return max(float(gap[i]), 0.0), float(ego.speed) - float(along)


def follow_action(action: Any, env: Any) -> np.ndarray:
    """Adaptive cruise on a forward sensor: hold the speed, brake for what is ahead, follow the route.

    A fallback a production car has, not a privileged one: the longitudinal command is IDM's with
    the desired speed set to the current one (so it never speeds up while engaged) against
    `lead_gap`'s nearest object, ``-a_max (s*/s)^2`` with ``s* = s0 + max(0, v T + v dv /
    (2 sqrt(a_max b)))`` (highway-env's IDM parameters); nothing in the corridor: 0 (hold). It
    never reverses (`stop_acceleration` bounds it). The steering is `recover_action`'s, towards
    the route's target point. Crossing traffic is seen only once it is in front of the car.

    Returns:
        (2,) float32 ``[acceleration, steering]`` in [-1, 1] (highway-env ``ContinuousAction``).
    """
    out = _checked_pair(action, "follow_action")
    lead = lead_gap(env)
    acceleration = 0.0
    if lead is not None:
        gap, closing = lead
        v = max(float(env.unwrapped.vehicle.speed), 0.0)
        wanted = _IDM_GAP_M + max(
            0.0, v * _IDM_TIME_S + v * closing / (2.0 * np.sqrt(_IDM_ACC_MAX * _IDM_DECEL))
        )
        acceleration = -_IDM_ACC_MAX * (wanted / max(gap, 1e-3)) ** 2
    normalised = float(np.clip(acceleration / _acceleration_scale(env), -1.0, 1.0))
    out[0] = max(normalised, stop_acceleration(env))
    out[1] = _route_steering(env)
    return out


@functools.cache
def _fallback_expert() -> Any:
    # One expert per process: its per-vehicle state (the shadow IDM driver) lives on each ego
    # vehicle under this object's id, so it must outlive a single tick.
    from vlaad_plugin.policies.expert import PrivilegedExpert

    return PrivilegedExpert(check_every=1)


def expert_action(action: Any, env: Any) -> np.ndarray:
    """The tick handed to a fallback controller: the privileged expert's action.

    The Simplex pattern: while the risk is high a simpler controller drives, here
    `vlaad_plugin.policies.expert.PrivilegedExpert` (IDM + MOBIL along the route, and in urban
    scenes a look-ahead over speed caps, re-decided on every engaged tick). It reads every actor's
    state, so a shield row with it bounds what a capable fallback can add; a deployed stack brings
    its own planner (`ShieldedAgent(..., safe_action=my_fallback)`). The agent's action is only
    checked for shape.

    Returns:
        (2,) float32 ``[acceleration, steering]`` in [-1, 1] (highway-env ``ContinuousAction``).
    """
    _checked_pair(action, "expert_action")
    return np.asarray(_fallback_expert().act(env), dtype=np.float32)


SAFE_ACTIONS = {
    "brake": brake_action,
    "recover": recover_action,
    "follow": follow_action,
    "expert": expert_action,
}
"""A shield's safe actions by name, each ``(action, env) -> action`` (`ShieldAgentFactory.action`)."""


class ShieldedRisk:
    """A risk source behind the shield: stepping it steps the source and updates the shield.

    It is what `ShieldedAgent` exposes as its ``token`` (so the closed-loop rollout times it and
    records its risk trace), and its `stats` carry the source's counters plus ``shield_episode``:
    this episode's ``ticks``, ``interventions`` (ticks overridden), ``engagements`` and
    ``intervals`` (``[start, end)`` ticks of each engagement).
    """

    def __init__(self, source: Any, shield: RiskShield) -> None:
        if not (hasattr(source, "step") and hasattr(source, "reset")):
            raise TypeError(
                f"expected a risk source with step/reset (a RiskToken, OracleToken, ...), got "
                f"{type(source).__name__}"
            )
        self.source = source
        self.shield = shield
        self.reset_episode()

    def reset_episode(self) -> None:
        self.episode: dict[str, Any] = {
            "ticks": 0,
            "interventions": 0,
            "engagements": 0,
            "intervals": [],
        }

    def bind(self, env: Any) -> None:
        """Hand ``env`` to an env-bound source (the oracle, the placebo); others ignore it."""
        bind = getattr(self.source, "bind", None)
        if bind is not None:
            bind(env)

    def propose(self, action: Any) -> None:
        """Hand the agent's proposed action of this tick to a source that reads it (the brake
        oracle, `vlaad_plugin.sim.oracle.OracleToken.propose`); others ignore it."""
        _propose(self.source, action)

    def reset(self, *args: Any, **kwargs: Any) -> None:
        """A new episode: the source, the shield's state and the episode log start afresh."""
        self.source.reset(*args, **kwargs)
        self.shield.reset()
        self.reset_episode()

    @property
    def ready(self) -> Any:
        return getattr(self.source, "ready", True)

    @property
    def stats(self) -> dict[str, Any]:
        ep = self.episode
        out = dict(getattr(self.source, "stats", {}) or {})
        out["shield_episode"] = {**ep, "intervals": [list(iv) for iv in ep["intervals"]]}
        return out

    def step(self, frames: Any = None) -> float:
        """Step the source, update the shield, log; returns the risk."""
        risk = float(self.source.step(frames))
        was = self.shield.engaged
        engaged = self.shield.update(risk)
        ep = self.episode
        if engaged:
            ep["interventions"] += 1
            if not was:
                ep["engagements"] += 1
                ep["intervals"].append([ep["ticks"], ep["ticks"] + 1])
            else:
                ep["intervals"][-1][1] = ep["ticks"] + 1
        ep["ticks"] += 1
        return risk


def _propose(source: Any, action: Any) -> None:
    propose = getattr(source, "propose", None)
    if propose is not None:
        propose(action)


class ShieldedAgent:
    """A closed-loop agent (``reset()`` / ``act(env, frame)``) behind a risk shield.

    Args:
        agent: the agent (or a callable ``agent(env, frame)``); it is called on every tick, also
            while the shield is engaged, so its own state (controllers, action queues, its own
            token) runs on as without the shield. It acts first; its action is then proposed to
            the risk source (read by the brake oracle, ignored by the others) and the source is
            stepped, so the shield decides on this tick's proposal.
        risk: the shield's risk source (a `RiskToken`, or an env-bound `OracleToken`).
        config: a `ShieldConfig` (or a `RiskShield`); choose its threshold on training
            configurations.
        safe_action: ``(action, env) -> action`` while engaged (default `brake_action`; see
            `SAFE_ACTIONS`).

    Attributes:
        token: the `ShieldedRisk` the rollout steps through (its ``stats`` hold the episode log).
        shield: the `RiskShield` (counters across episodes).
    """

    def __init__(
        self,
        agent: Any,
        risk: Any,
        config: ShieldConfig | RiskShield | None = None,
        *,
        safe_action: Any = brake_action,
    ) -> None:
        if not (callable(getattr(agent, "act", None)) or callable(agent)):
            raise TypeError(f"expected an agent with act(env, frame), got {type(agent).__name__}")
        self.agent = agent
        self.shield = make_shield(config)
        self.token: Any = ShieldedRisk(risk, self.shield)
        self.safe_action = safe_action

    @property
    def episode(self) -> dict[str, Any]:
        """This episode's shield log (see `ShieldedRisk`)."""
        return self.token.stats["shield_episode"]

    def reset(self) -> None:
        if hasattr(self.agent, "reset"):
            self.agent.reset()
        self.token.reset()

    def act(self, env: Any, frame: Any) -> Any:
        self.token.bind(env)
        act = self.agent.act if hasattr(self.agent, "act") else self.agent
        action = act(env, frame)
        self.token.propose(action)
        self.token.step(frame)  # updates the shield (through the rollout's timer, if any)
        return self.safe_action(action, env) if self.shield.engaged else action


@dataclass(frozen=True)
class ShieldAgentFactory:
    """A picklable factory of a `ShieldedAgent` for `vlaad_plugin.closedloop.rollout.evaluate`.

    Attributes:
        agent: the factory of the agent to shield (``build() -> agent``; e.g. a recipe's
            baseline agent factory).
        risk: ``"token"`` (a `RiskToken` over ``scorer_dir``) or ``"oracle"`` (`OracleToken`).
        config: the shield's `ShieldConfig`.
        scorer_dir: the scorer of the ``"token"`` source.
        frame_stride: ticks per token frame.
        oracle: ``(name, value)`` pairs of the oracle's `vlaad_plugin.sim.oracle.OracleConfig`
            (``"oracle"`` source; empty: its defaults).
        action: the safe action's name in `SAFE_ACTIONS` (``"brake"``, ``"recover"``,
            ``"expert"``).
    """

    agent: Any
    risk: str = "token"
    config: ShieldConfig = field(default_factory=ShieldConfig)
    scorer_dir: str | None = None
    frame_stride: int = DEFAULT_RATES.frame_stride
    oracle: tuple[tuple[str, Any], ...] = ()
    action: str = "brake"

    def __post_init__(self) -> None:
        if self.action not in SAFE_ACTIONS:
            raise ValueError(
                f"ShieldAgentFactory.action: expected one of {tuple(SAFE_ACTIONS)}, got "
                f"{self.action!r}"
            )
        if self.risk not in RISK_SOURCES:
            raise ValueError(
                f"ShieldAgentFactory.risk: expected one of {RISK_SOURCES}, got {self.risk!r}"
            )
        if (self.risk == "token") != (self.scorer_dir is not None):
            raise ValueError(
                "ShieldAgentFactory: a 'token' shield needs scorer_dir, an 'oracle' one none; got "
                f"risk={self.risk!r}, scorer_dir={self.scorer_dir!r}"
            )

    @property
    def policy_dir(self) -> str | None:
        """The wrapped agent's checkpoint (`closedloop.rollout.cached_agent` rebuilds on change)."""
        return getattr(self.agent, "policy_dir", None)

    def source(self) -> Any:
        """A fresh risk source of this factory's kind."""
        if self.risk == "oracle":
            # Local: the simulator room needs the [highway] extra; the shield itself does not.
            from vlaad_plugin.sim.oracle import OracleConfig, OracleToken

            config = OracleConfig(**dict(self.oracle))
            # The takeover model asks whether the expert fallback can still avoid the crash.
            driver = _fallback_expert().act if config.model == "takeover" else None
            return OracleToken(config, driver=driver)
        return RiskToken.from_pretrained(self.scorer_dir, frame_stride=self.frame_stride)

    def build(self) -> ShieldedAgent:
        return ShieldedAgent(
            self.agent.build(), self.source(), self.config, safe_action=SAFE_ACTIONS[self.action]
        )


class RiskTraces:
    """Several risk sources stepped together: returns the first one's risk, keeps every trace.

    ``stats["traces"]`` holds this episode's per-tick risks by source name.
    """

    def __init__(self, sources: dict[str, Any]) -> None:
        if not sources:
            raise ValueError("RiskTraces expected at least one risk source, got none")
        self.sources = dict(sources)
        self.traces: dict[str, list[float]] = {k: [] for k in self.sources}

    def bind(self, env: Any) -> None:
        for source in self.sources.values():
            bind = getattr(source, "bind", None)
            if bind is not None:
                bind(env)

    def reset(self, *args: Any, **kwargs: Any) -> None:
        for source in self.sources.values():
            source.reset(*args, **kwargs)
        self.traces = {k: [] for k in self.sources}

    def propose(self, action: Any) -> None:
        for source in self.sources.values():
            _propose(source, action)

    @property
    def stats(self) -> dict[str, Any]:
        return {"traces": {k: [round(r, 5) for r in v] for k, v in self.traces.items()}}

    def step(self, frames: Any = None) -> float:
        risks = {k: float(s.step(frames)) for k, s in self.sources.items()}
        for k, r in risks.items():
            self.traces[k].append(r)
        return risks[next(iter(self.sources))]


class TracedAgent:
    """An agent driven unchanged while risk sources watch: the shield threshold's calibration.

    Args:
        agent: the closed-loop agent (it never sees the risks).
        sources: ``{name: risk source}`` (a `RiskToken`, an env-bound `OracleToken`, ...).

    The rollout records the first source's trace as ``risk``; every trace is in the record's
    ``token_stats["traces"]`` (read by
    `vlaad_plugin.closedloop.shield_metrics.calibrate_thresholds`).
    """

    def __init__(self, agent: Any, sources: dict[str, Any]) -> None:
        self.agent = agent
        self.token: Any = RiskTraces(sources)

    def reset(self) -> None:
        if hasattr(self.agent, "reset"):
            self.agent.reset()
        self.token.reset()

    def act(self, env: Any, frame: Any) -> Any:
        self.token.bind(env)
        act = self.agent.act if hasattr(self.agent, "act") else self.agent
        action = act(env, frame)
        self.token.propose(action)
        self.token.step(frame)
        return action


@dataclass(frozen=True)
class TraceAgentFactory:
    """A picklable factory of a `TracedAgent` watched by the VLAAD token and/or the oracle.

    Attributes:
        agent: the factory of the agent to watch.
        scorer_dir: the scorer of the ``"token"`` trace (None: no token trace).
        oracle: also trace the oracle (``"oracle"``).
        frame_stride: ticks per token frame.
        others: ``((name, scorer_dir), ...)``: more tokens traced under their own names on the
            same episodes (paired comparisons of scorers); after ``"token"`` and ``"oracle"``.
        oracles: ``((name, pairs), ...)``: more oracles traced under their own names, each with
            the ``(name, value)`` pairs of its `vlaad_plugin.sim.oracle.OracleConfig` (e.g. the
            lookahead model); after ``others``.
        oracle_config: the ``"oracle"`` trace's `OracleConfig` pairs (empty: its defaults).
    """

    agent: Any
    scorer_dir: str | None = None
    oracle: bool = True
    frame_stride: int = DEFAULT_RATES.frame_stride
    others: tuple[tuple[str, str], ...] = ()
    oracles: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    oracle_config: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        names = [name for name, _ in self.others] + [name for name, _ in self.oracles]
        taken = {"token", "oracle"} & set(names)
        if taken or len(set(names)) != len(names):
            raise ValueError(
                f"TraceAgentFactory.others and .oracles: expected unique names other than "
                f"'token' and 'oracle', got {names}"
            )

    @property
    def policy_dir(self) -> str | None:
        """The wrapped agent's checkpoint (`closedloop.rollout.cached_agent` rebuilds on change)."""
        return getattr(self.agent, "policy_dir", None)

    def build(self) -> TracedAgent:
        sources: dict[str, Any] = {}
        if self.scorer_dir is not None:
            sources["token"] = ShieldAgentFactory(
                None, "token", scorer_dir=self.scorer_dir, frame_stride=self.frame_stride
            ).source()
        if self.oracle:
            sources["oracle"] = ShieldAgentFactory(
                None, "oracle", oracle=self.oracle_config
            ).source()
        for name, scorer_dir in self.others:
            sources[name] = ShieldAgentFactory(
                None, "token", scorer_dir=scorer_dir, frame_stride=self.frame_stride
            ).source()
        for name, pairs in self.oracles:
            sources[name] = ShieldAgentFactory(None, "oracle", oracle=tuple(pairs)).source()
        return TracedAgent(self.agent.build(), sources)
