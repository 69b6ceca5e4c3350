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

**The lookahead model** (``OracleConfig(model="lookahead")``) answers "what if the ego kept its
controls?" instead: it copies the road (its vehicles, objects and pedestrians; the lane network
is shared, read-only) and runs highway-env's own physics and drivers forward for ``horizon_s`` at
the env's simulation rate, the ego holding the last controls it applied (steering and
acceleration), every other vehicle driving on as its IDM/MOBIL model decides, reacting to the
ego and to each other; ``ttc`` is the first sub-step at which the ego's copy has crashed into an
actor, or has hit the roadside by the env's own rule (`vlaad_plugin.sim.env.beyond_roadside`,
checked at every control tick as `CollideEnv` does; a roadside is invisible to the
constant-velocity model, which knows no road). It
sees what the constant-velocity model cannot (curved lanes, a leader braking, a vehicle turning
across the ego's path) and nothing the current state does not determine: the real env is not
stepped, its random generators are not drawn from, and vehicles the env would spawn later are
absent. Actors farther than ``radius_m`` from the ego are left out of the copy (they cannot
reach it within the horizon at these scenarios' speeds; this is what makes it affordable). It
costs a simulation of ``horizon_s`` per call, so `OracleToken` recomputes it every
``period_ticks`` ticks and holds the value in between (4 Hz at the default rates, the token's
frame rate).

**The takeover model** (``OracleConfig(model="takeover")``) asks what a fallback shield needs
to know: "if the agent drives on until the next check, can the fallback still avoid the
crash?" It runs the lookahead (the ego holding its controls); when that predicts no contact,
the risk is 0. Otherwise it runs a second copy in which the ego holds its controls for
``takeover_ticks`` control ticks (by default ``period_ticks``: until the next check) and a
*driver* takes over after that: a callable ``driver(view) -> (2,) action`` in the env's
continuous action convention, called every control tick with a view of the copy (``road``,
``vehicle``, ``controlled_vehicles``, ``config``, ``scenario``); the shield passes the
privileged expert that is its safe action (`vlaad_plugin.adapters.shield.expert_action`).
``ttc`` is that copy's first contact. A shield on it engages only when a takeover after the
next check would come too late, the latest moment the fallback can still act, so a tight but
recoverable moment costs no override.

**The brake model** (``OracleConfig(model="brake")``, its arithmetic in
`vlaad_plugin.sim.brake_model`) asks a safety filter's question of the
agent's *proposed* action: "if the ego applied these controls for ``takeover_ticks`` control
ticks and then braked as hard as the env allows, steering held, until it stands, would it
still touch anybody or hit the roadside?" Everybody else keeps their current velocity (the
constant-velocity model's assumption), except vehicles behind the ego driving its way (within
45 degrees of its heading): they are its followers, and braking for a car ahead is their
driver's task (their IDM does it). The ego's path is the env's own kinematic bicycle model
(`Vehicle.step`: position, heading and speed integrated at the simulation rate, the speed
floored at 0 while braking); the boxes' overlap is tested at every sub-step in the ego's frame
of that moment, and the roadside at every control tick by the env's rule over the lanes of the
ego's road segment (``roadside="closest"``: over the lane closest to the predicted pose, the one
the env's own check would read). With ``escape="brake_or_cruise"`` a proposal braking cannot
save gets a second way out, the speed held in lane (highway-env's lane keeping): where a car
standing in a junction is still hit, driving on may clear it; ``ttc`` is then the later contact
of the two. ``ttc`` is the first contact within ``horizon_s``. A horizon shorter than
the braking time misses contacts the braking car would still reach, so a shield gives it
``BRAKE_HORIZON_S`` (6 s: full braking from 30 m/s). With ``proposal=True`` the controls are
the agent's action of this tick (``OracleToken.propose``, which
`vlaad_plugin.adapters.shield.ShieldedAgent` calls before stepping the risk); without, the last
controls the ego applied. No copy of the road is made (0.9-2.4 ms a call on this VM with the
default rules, `benchmarks/bench_oracle.py --brake`, against 30-500 ms for the lookahead), so a
shield can ask it on every tick: it engages only when the proposal leaves no room to brake, and
then hands that tick to its safe action.

`OracleToken` puts it behind the `RiskToken` surface the agents call (``reset()``,
``step(frame) -> float``, ``ready``, ``stats``); since agents hand their token frames, not the
env, the token reads the env it was last `OracleToken.bind`-ed to (the shield and the oracle
rows bind it every tick before the agent acts).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaad_plugin.sim.actors import distance, others
from vlaad_plugin.sim.brake_model import brake_ttc
from vlaad_plugin.sim.env import beyond_roadside
from vlaad_plugin.strict import (
    StrictConfig,
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_optional_int,
)

__all__ = [
    "ACTOR_MODELS",
    "BRAKE_HORIZON_S",
    "BRAKE_STEERING",
    "DEFAULT_HORIZON_S",
    "ESCAPES",
    "MODELS",
    "OracleConfig",
    "OracleToken",
    "ROADSIDE_MODELS",
    "oracle_pairs",
    "oracle_risk",
    "time_to_collision",
]


DEFAULT_HORIZON_S = 3.0
"""The oracle's horizon, and "a collision within the horizon" of the shield's threshold labels
and false interventions (`vlaad_plugin.closedloop.shield_metrics`)."""
BRAKE_HORIZON_S = 6.0
"""The brake model's horizon as the shield asks it (``vlaad demo --shield-oracle brake``): the
time full braking takes to stop a car at 30 m/s at 5 m/s^2, so no reachable contact is missed."""
MODELS = ("constant_velocity", "lookahead", "takeover", "brake")
"""How the oracle predicts the next ``horizon_s`` seconds (see the module docstring)."""
ACTOR_MODELS = ("constant_velocity", "route")
"""How the brake model moves everybody else (`OracleConfig.actors`)."""
ROADSIDE_MODELS = ("segment", "closest")
"""Which lanes the brake model's roadside test reads (`OracleConfig.roadside`)."""
BRAKE_STEERING = ("hold", "lane")
"""How the brake model steers while it brakes (`OracleConfig.brake_steering`)."""
ESCAPES = ("brake", "brake_or_cruise")
"""Which ways out after the proposal the brake model tries (`OracleConfig.escape`)."""


@dataclass(frozen=True)
class OracleConfig(StrictConfig):
    """How the oracle maps the current state to a risk.

    Attributes:
        horizon_s: a predicted contact this far ahead or further gives risk 0 (seconds).
        margin_m: clearance added around both boxes on each axis (metres; constant-velocity
            model only: the lookahead uses highway-env's own collision test).
        model: ``"constant_velocity"`` (the default, every row so far) or ``"lookahead"``
            (highway-env's physics and drivers run forward on a copy of the road).
        radius_m: lookahead only: actors farther than this from the ego are left out of the copy.
        period_ticks: `OracleToken` recomputes the risk every this many ticks and holds it in
            between (1: every tick).
        takeover_ticks: takeover and brake: control ticks the ego holds its controls before the
            driver takes over or the brake starts (None: ``period_ticks``, i.e. until the
            token's next check).
        proposal: the ego's controls in the prediction are the agent's proposed action of this
            tick (`OracleToken.propose`) instead of the last ones it applied (lookahead,
            takeover and brake models; the constant-velocity model ignores the ego's controls).
        actors: brake model only: how the others move, ``"constant_velocity"`` (current
            heading) or ``"route"`` (along their planned routes at constant speed, on lane
            centres: highway-env's own conflict prediction; actors beyond ``radius_m`` left out).
        roadside: brake model only: which lanes the roadside test reads at each predicted
            control tick, ``"segment"`` (the lanes of the ego's current road segment, the
            default: a path that merges onto the next road counts as leaving the road) or
            ``"closest"`` (the env's own rule at the predicted pose: the lane of the whole
            network closest to it, heading included, as ``Vehicle.on_state_update`` picks it).
        brake_steering: brake model only: the steering while it brakes, ``"hold"`` (the
            proposal's, the default) or ``"lane"`` (highway-env's lane keeping,
            ``ControlledVehicle.steering_control``, on the lane closest to the pose where the
            brake starts and the next ones at their ends, within the env's steering range): a
            fallback that brakes in its lane, as an emergency brake with lane keeping would.
        escape: brake model only: the ways out after the proposal, ``"brake"`` (full braking,
            the default) or ``"brake_or_cruise"`` (full braking, or else the speed held in lane
            with highway-env's lane keeping: the proposal counts as unsafe only when neither
            avoids a contact, and ``ttc`` is the later of the two). Where stopping is not safe
            (a crossing lane, a junction) driving on may be.
    """

    horizon_s: float = DEFAULT_HORIZON_S
    margin_m: float = 0.0
    model: str = "constant_velocity"
    radius_m: float = 100.0
    period_ticks: int = 1
    takeover_ticks: int | None = None
    proposal: bool = False
    actors: str = "constant_velocity"
    roadside: str = "segment"
    brake_steering: str = "hold"
    escape: str = "brake"

    def __post_init__(self) -> None:
        check_float(self, "horizon_s", minimum=0.0, inclusive=False)
        check_float(self, "margin_m", minimum=0.0)
        check_choice(self, "model", MODELS)
        check_float(self, "radius_m", minimum=0.0, inclusive=False)
        check_int(self, "period_ticks", minimum=1)
        check_optional_int(self, "takeover_ticks", minimum=0)
        check_bool(self, "proposal")
        check_choice(self, "actors", ACTOR_MODELS)
        check_choice(self, "roadside", ROADSIDE_MODELS)
        check_choice(self, "brake_steering", BRAKE_STEERING)
        check_choice(self, "escape", ESCAPES)
        for field, why in (
            ("actors", "predicts the others along their routes"),
            ("roadside", "reads lanes for its roadside test"),
            ("brake_steering", "brakes"),
            ("escape", "tries ways out"),
        ):
            value = getattr(self, field)
            if value != type(self).__dataclass_fields__[field].default and self.model != "brake":
                raise ValueError(
                    f"OracleConfig.{field}: only the brake model {why} (the lookahead and "
                    f"takeover models drive a copy of the road); got {field}={value!r} with "
                    f"model={self.model!r}"
                )
        if self.proposal and self.model == "constant_velocity":
            raise ValueError(
                "OracleConfig.proposal: the constant_velocity model ignores the ego's controls; "
                "use the lookahead, takeover or brake model"
            )
        if self.model != "constant_velocity" and self.margin_m:
            raise ValueError(
                f"OracleConfig.margin_m: the {self.model} model uses highway-env's own collision "
                f"test and takes no margin; got margin_m={self.margin_m}"
            )


def oracle_pairs(spec: str) -> tuple[tuple[str, Any], ...]:
    """``"model:lookahead,radius_m:60"`` -> the ``(name, value)`` pairs of a valid `OracleConfig`
    (values typed as the fields' defaults; an unknown field or bad value is a ``ValueError``)."""
    defaults = OracleConfig()
    pairs = []
    for item in (part.strip() for part in spec.split(",")):
        key, sep, text = item.partition(":")
        if not sep or not hasattr(defaults, key):
            raise ValueError(
                f"oracle spec {spec!r}: expected KEY:VALUE items with KEY one of "
                f"{[f.name for f in dataclasses.fields(OracleConfig)]}, got {item!r}"
            )
        default = getattr(defaults, key)
        kind = int if default is None else type(default)  # the optional fields are counts
        try:
            value = _flag(text) if kind is bool else kind(text)
        except ValueError as err:
            raise ValueError(f"oracle spec {spec!r}: {key}: {err}") from None
        pairs.append((key, value))
    OracleConfig(**dict(pairs))  # validates
    return tuple(pairs)


def _flag(text: str) -> bool:
    if text.lower() in ("true", "1"):
        return True
    if text.lower() in ("false", "0"):
        return False
    raise ValueError(f"expected true or false, got {text!r}")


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


def time_to_collision(
    env: Any,
    config: OracleConfig | None = None,
    vehicle: Any = None,
    driver: Any = None,
    proposal: Any = None,
) -> float:
    """Seconds until the ego's box first overlaps an actor's, under the config's model.

    Args:
        env: a `vlaad_plugin.sim.make_env` env (or its unwrapped highway-env env).
        config: the model, horizon and margin (default `OracleConfig()`: constant velocities).
        vehicle: whose time to collision (default: the env's ego, ``unwrapped.vehicle``; any
            other controlled vehicle of a multi-agent env).
        driver: the takeover model's driver (module docstring); required by it, refused by the
            other models.
        proposal: the agent's proposed ``(2,)`` action in the env's continuous convention;
            required when ``config.proposal``, refused otherwise.

    Returns:
        The time to collision in ``[0, horizon_s]``, or ``inf`` when no contact is predicted
        within the horizon. Reads only the current state: the env is never stepped (the
        lookahead model steps a copy of its road).
    """
    config = config or OracleConfig()
    u = env.unwrapped if hasattr(env, "unwrapped") else env
    ego = u.vehicle if vehicle is None else vehicle
    if (driver is not None) != (config.model == "takeover"):
        raise ValueError(
            f"time_to_collision: the takeover model needs a driver and the others take none; "
            f"got model={config.model!r}, driver={driver!r}"
        )
    if (proposal is not None) != config.proposal:
        raise ValueError(
            "time_to_collision: OracleConfig(proposal=True) needs the agent's proposed action "
            f"and proposal=False takes none; got proposal={config.proposal}, {proposal!r}"
        )
    controls = None if proposal is None else _controls(u, proposal, config.model)
    if config.model == "brake":
        return brake_ttc(u, ego, config, controls)
    if config.model == "lookahead":
        return _lookahead_ttc(u, ego, config, controls=controls)
    if config.model == "takeover":
        if math.isinf(_lookahead_ttc(u, ego, config, controls=controls)):
            return math.inf  # holding on is safe: nothing for the fallback to avoid
        _continuous(u, "takeover")
        # The scenario as the expert reads it off the env it is handed (`make_env`'s wrapper).
        scenario = getattr(env, "scenario", None)
        return _lookahead_ttc(u, ego, config, driver, scenario, controls)
    actors = others(u.road, ego)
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


def _continuous(u: Any, model: str) -> None:
    if not hasattr(u.action_type, "get_action"):
        raise ValueError(
            f"time_to_collision: the {model} model drives one continuous-action ego; got "
            f"action type {type(u.action_type).__name__}"
        )


def _controls(u: Any, proposal: Any, model: str) -> dict[str, float]:
    """A proposed ``(2,)`` normalised action -> the ego's ``{"acceleration", "steering"}``."""
    _continuous(u, model)
    action = np.asarray(proposal, dtype=np.float64)
    if action.shape != (2,) or not np.all(np.isfinite(action)):
        raise ValueError(
            f"time_to_collision: expected a finite (2,) [acceleration, steering] proposal, got "
            f"{action.shape} {action.tolist()}"
        )
    return dict(u.action_type.get_action(action))


class _View:
    """What the takeover driver sees of a copy of the road (the env surface the expert reads)."""

    def __init__(self, road: Any, vehicle: Any, config: Any, scenario: Any) -> None:
        self.road, self.vehicle, self.config, self.scenario = road, vehicle, config, scenario

    @property
    def controlled_vehicles(self) -> list[Any]:
        return [self.vehicle]


def _lookahead_ttc(
    u: Any,
    ego: Any,
    config: OracleConfig,
    driver: Any = None,
    scenario: Any = None,
    controls: dict | None = None,
) -> float:
    """The lookahead model's time to collision (module docstring): a copy of the road, run on;
    with ``driver``, it drives the ego's copy from control tick ``takeover_ticks`` on; with
    ``controls``, the ego's copy holds those instead of its last ones."""
    if ego.crashed:
        return 0.0
    road = u.road
    # Copy only what can move: the lane network (and its regulation) stays shared, read-only,
    # and an actor farther than radius_m maps to None, dropped from the copy below.
    memo: dict[int, Any] = {id(road.network): road.network}
    memo.update((id(lane), lane) for lane in road.network.lanes_list())  # vehicles point at lanes
    for actor in others(u.road, ego):
        if distance(actor, ego) > config.radius_m:
            memo[id(actor)] = None
    sim = copy.deepcopy(road, memo)
    sim.vehicles = [v for v in sim.vehicles if v is not None]
    sim.objects = [o for o in sim.objects if o is not None]
    twin = memo[id(ego)]  # the ego's copy
    if controls is not None:
        twin.action = dict(controls)
    sim_hz = float(u.config["simulation_frequency"])
    per_tick = max(1, int(sim_hz // float(u.config["policy_frequency"])))
    if driver is not None:
        view = _View(sim, twin, u.config, scenario)
        action_type = u.action_type
        takeover = config.period_ticks if config.takeover_ticks is None else config.takeover_ticks
    for k in range(1, int(round(config.horizon_s * sim_hz)) + 1):
        tick, sub = divmod(k - 1, per_tick)  # control tick of this sub-step (from 0)
        if driver is not None and sub == 0 and tick >= takeover:
            twin.act(action_type.get_action(np.asarray(driver(view), dtype=np.float64)))
        sim.act()  # the ego's copy keeps its stored action; every IDM driver decides anew
        sim.step(1.0 / sim_hz)
        if twin.crashed or (k % per_tick == 0 and beyond_roadside(twin) is not None):
            return k / sim_hz
    return math.inf


def oracle_risk(
    env: Any,
    config: OracleConfig | None = None,
    vehicle: Any = None,
    driver: Any = None,
    proposal: Any = None,
) -> float:
    """``clip(1 - ttc / horizon_s, 0, 1)`` of `time_to_collision` (see the module docstring)."""
    config = config or OracleConfig()
    ttc = time_to_collision(env, config, vehicle, driver, proposal)
    if math.isinf(ttc):
        return 0.0
    return float(min(1.0, max(0.0, 1.0 - ttc / config.horizon_s)))


class OracleToken:
    """`oracle_risk` behind the `RiskToken` surface agents call (one stream).

    Args:
        config: the oracle's model, horizon and margin.
        driver: the takeover model's driver (`time_to_collision`).

    ``bind(env)`` before the agent acts each tick (the agent hands ``step`` a frame, which the
    oracle ignores); ``step`` returns the bound env's current `oracle_risk`, recomputed on the
    first tick of an episode and every ``config.period_ticks`` ticks after it, held in between.
    With ``config.proposal``, ``propose(action)`` hands it the agent's action of this tick
    before ``step`` (`wants_proposal` says so; each proposal serves one step).
    """

    def __init__(self, config: OracleConfig | None = None, driver: Any = None) -> None:
        self.config = config or OracleConfig()
        self.driver = driver
        self.env: Any = None
        self._stats = {"ticks": 0}
        self._since = 0  # ticks since the held risk was computed (0: compute on the next step)
        self._held = 0.0
        self._proposal: Any = None

    @property
    def wants_proposal(self) -> bool:
        """Whether `step` reads the agent's proposed action (`propose`) of each tick."""
        return self.config.proposal

    def propose(self, action: Any) -> None:
        """The agent's proposed action of this tick, for the next `step` (ignored unless
        `wants_proposal`)."""
        if self.config.proposal:
            self._proposal = np.array(action, dtype=np.float64, copy=True)

    def bind(self, env: Any) -> OracleToken:
        """Read the risk from ``env`` from now on (returns self)."""
        self.env = env
        return self

    def reset(self, streams: Any = None) -> None:
        """A new episode: the next step computes afresh (the oracle keeps no other history)."""
        self._since = 0
        self._proposal = None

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
        proposal, self._proposal = self._proposal, None
        if self.config.proposal and proposal is None:
            raise RuntimeError(
                "OracleToken.step: this oracle reads the agent's proposed action; call "
                "propose(action) before each step (ShieldedAgent does)"
            )
        if self._since == 0:
            self._held = oracle_risk(self.env, self.config, driver=self.driver, proposal=proposal)
        self._since = (self._since + 1) % self.config.period_ticks
        return self._held

    def __repr__(self) -> str:
        c = self.config
        return (
            f"OracleToken(model={c.model!r}, horizon_s={c.horizon_s:g}, margin_m={c.margin_m:g}, "
            f"period_ticks={c.period_ticks})"
        )
