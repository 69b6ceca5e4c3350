"""`make_env`: highway-env scenarios with continuous control, pedestrians, infraction logs, frames.

A little over 600 lines: `CollideEnv` is one wrapper whose reset, step, scene set-up and
infraction logging share private state; splitting it would spread one class over modules.
"""

from __future__ import annotations

import importlib
import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # before pygame initialises a display
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# SDL's own SIGINT/SIGTERM handlers turn both into a quit event nobody reads: once highway-env had
# rendered a frame, Ctrl-C and `kill` no longer stopped a collection or a demo
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium.utils import RecordConstructorArgs  # noqa: E402

from vlaad_plugin.rates import Rates  # noqa: E402
from vlaad_plugin.sim.actors import (  # noqa: E402
    Pedestrian,
    actor_class,
    actor_id,
    instrument_road,
)
from vlaad_plugin.sim.cameras import PEDESTRIAN_COLOR, draw_frame  # noqa: E402
from vlaad_plugin.sim.clocks import check_simulation_hz, resolve_rates  # noqa: E402
from vlaad_plugin.sim.lane_search import index_network  # noqa: E402
from vlaad_plugin.sim.scenarios import get_scenario, scenario_config_name  # noqa: E402

__all__ = [
    "CollideEnv",
    "NullObservation",
    "make_env",
    "render_frame",
    "beyond_roadside",
    "past_lane_edge",
    "ego_frame",
    "OBSERVATIONS",
    "EGO_COLOR",
    "OTHER_COLOR",
    "PEDESTRIAN_COLOR",
]

OBSERVATIONS = ("kinematics", "rgb", "none")
EGO_COLOR = (50, 200, 0)
OTHER_COLOR = (100, 200, 255)
OFFROAD_MARGIN_M = 1.0  # centre this far beyond the outer lane edge = hit the roadside
_OUR_KEYS = ("pedestrians", "obstacles", "ego_on_ramp")


def ego_frame(origin_xy, heading: float, points_xy) -> np.ndarray:
    """World points -> the ego frame at (origin, heading): x forward, y left, metres.

    highway-env's world has y pointing down on screen (to the right of a vehicle driving +x), so
    "left" is ``-`` the usual rotation's second axis.

    Args:
        origin_xy: (2,) ego position.
        heading: ego heading [rad].
        points_xy: (..., 2) world points.
    """
    d = np.asarray(points_xy, dtype=np.float64) - np.asarray(origin_xy, dtype=np.float64)
    c, s = math.cos(heading), math.sin(heading)
    x = d[..., 0] * c + d[..., 1] * s
    y = d[..., 0] * s - d[..., 1] * c
    return np.stack([x, y], axis=-1)


def beyond_roadside(vehicle) -> float | None:
    """Metres past its lane's edge when ``vehicle`` has hit the roadside, else None.

    The roadside rule of `CollideEnv`: the centre more than `OFFROAD_MARGIN_M` beyond the edge of
    the closest lane (within the mapped road: past a lane's end is an exit, not a roadside).
    """
    lane = vehicle.lane
    return None if lane is None else past_lane_edge(lane, vehicle.position)


def past_lane_edge(lane, point) -> float | None:
    """Metres past ``lane``'s edge at ``point`` when more than `OFFROAD_MARGIN_M` past it and
    within the lane's length (past its end is an exit), else None: the roadside rule of
    `beyond_roadside` for one lane and any point."""
    s, lat = lane.local_coordinates(point)
    if not 0.0 <= s <= lane.length:
        return None
    half = lane.width_at(s) / 2
    return abs(lat) - half if abs(lat) > half + OFFROAD_MARGIN_M else None


def _unwrap(env):
    return env.unwrapped if hasattr(env, "unwrapped") else env


def render_frame(env, *, vehicle=None) -> np.ndarray:
    """Render a top-down RGB frame centred on a vehicle, without touching highway-env's auto-render.

    Crashed vehicles and objects are drawn in their normal colours (highway-env paints them red:
    a label leak into dataset frames). Pedestrians are drawn as purple dots.

    Args:
        env: a `make_env` env (or its unwrapped highway-env env).
        vehicle: the vehicle to centre on (default: the first controlled vehicle).

    Returns:
        (S, S, 3) uint8 RGB, S = the env's ``frame_size``.
    """
    from highway_env.envs.common.graphics import EnvViewer

    u = _unwrap(env)
    if u.viewer is None:
        u.viewer = EnvViewer(u)
    return draw_frame(u, u.viewer, vehicle)  # (S, S, 3)


class CollideEnv(gym.Wrapper, RecordConstructorArgs):
    """A highway-env env with continuous control, infraction logging and our scenario additions.

    Built by `make_env`; see there for the arguments. Per step, ``info`` gains:

    - ``"infractions"``: the infractions that happened during this step (list of dicts, see
      `CollideEnv.infraction_log` for the fields);
    - ``"tick"``: control ticks done since reset; ``"frame"``: the 4 Hz frame index of this tick
      (``ceil(tick / frame_stride)``); ``"crashed"``: any controlled vehicle crashed.

    ``infraction_log`` holds every infraction since reset. Each entry has: ``type``
    (vehicle | pedestrian | layout | offroad), ``tick``, ``frame``, ``time_s``, ``agent`` (index
    of the controlled vehicle), ``message``, ``other_id``, ``other_class``, ``other_lane``,
    ``rel_position`` ([x forward, y left] m in the ego frame), ``rel_heading_deg``,
    ``ego_speed``, ``other_speed`` (m/s), ``ego_lane``, ``secondary`` (the ego had already
    crashed), ``scenario`` (configuration name) and ``seed``.
    """

    def __init__(
        self,
        scenario: str,
        *,
        variant: int = 0,
        seed: int | None = None,
        frame_size: int = 128,
        rates: Rates | None = None,
        control_hz: float | None = None,
        simulation_hz: float = 20,
        frame_hz: float | None = None,
        controlled_vehicles: int = 1,
        observation: str = "kinematics",
        duration_s: float | None = None,
        terminate_on_collision: bool = True,
        **overrides,
    ) -> None:
        RecordConstructorArgs.__init__(
            self,
            scenario=scenario,
            variant=variant,
            seed=seed,
            frame_size=frame_size,
            rates=rates,
            control_hz=control_hz,
            simulation_hz=simulation_hz,
            frame_hz=frame_hz,
            controlled_vehicles=controlled_vehicles,
            observation=observation,
            duration_s=duration_s,
            terminate_on_collision=terminate_on_collision,
            **overrides,
        )
        spec = get_scenario(scenario)
        config = spec.variant(variant)
        rates = resolve_rates(rates, control_hz=control_hz, frame_hz=frame_hz)
        check_simulation_hz(rates, simulation_hz)
        duration_s = _check_arguments(
            spec, frame_size, controlled_vehicles, observation, duration_s
        )
        import highway_env  # noqa: F401  (registers the envs)

        env_cls = _env_class(spec)
        valid = set(env_cls.default_config()) | set(_OUR_KEYS)
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise ValueError(
                f"unknown highway-env config key(s) {unknown} for {spec.env_id}; "
                f"valid keys: {sorted(valid)}"
            )
        config.update(overrides)
        self.scenario = scenario
        self.variant = variant
        self.scenario_config = scenario_config_name(scenario, variant)
        self.spec_info = spec
        self.frame_size = frame_size
        self.rates = rates
        self.control_hz = rates.control_hz
        self.simulation_hz = float(simulation_hz)
        self.frame_hz = rates.frame_hz
        self.frame_stride = rates.frame_stride
        self.duration_s = duration_s
        self.terminate_on_collision = bool(terminate_on_collision)
        self.n_pedestrians = int(config.pop("pedestrians", 0))
        self.n_obstacles = int(config.pop("obstacles", 0))
        self.ego_on_ramp = bool(config.pop("ego_on_ramp", False))
        if spec.spawn_per_s and "spawn_probability" in config:
            config["spawn_probability"] = min(1.0, config["spawn_probability"] / self.control_hz)
        config.update(
            _control_config(spec, rates, simulation_hz, controlled_vehicles, frame_size, duration_s)
        )
        inner = env_cls(config=config, render_mode="rgb_array")
        super().__init__(inner)
        self._observation = observation
        self.observation_space = self._space()
        self._pending_seed = seed
        self.last_seed: int | None = None
        self.infraction_log: list[dict] = []
        self.tick = 0
        self._extra_rng = np.random.default_rng(0)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        obs, info = self.env.reset(seed=seed, options=options)
        u = self.env.unwrapped
        self.last_seed = seed
        # Our additions draw from their own stream so the env's own randomness is untouched.
        extra_seed = seed if seed is not None else int(u.np_random.integers(2**31))
        self._extra_rng = np.random.default_rng([int(extra_seed), 7919])
        instrument_road(u.road)
        index_network(u.road.network)  # same lane answers, fewer lanes measured
        self.tick = 0
        self.infraction_log = []
        self._setup_scene()
        if self._observation == "none":
            u.observation_type = NullObservation(u)
        self.observation_space = self._space()
        obs = self._observe(obs)
        info = self._augment_info(info, [])
        return obs, info

    def step(self, action):
        u = self.env.unwrapped
        action = self._check_action(action)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.tick += 1
        new = self._collect_infractions()
        crashed = any(v.crashed for v in u.controlled_vehicles)
        if crashed and not self.terminate_on_collision:
            terminated = self._terminated_ignoring_crash()
        elif crashed:
            terminated = True
        truncated = bool(truncated or u.time >= self.duration_s - 1e-9)
        obs = self._observe(obs)
        info = self._augment_info(info, new)
        return obs, reward, bool(terminated), truncated, info

    def render(self):
        return render_frame(self)

    def close(self):
        self.env.close()

    # ------------------------------------------------------------------ helpers
    @property
    def controlled(self) -> list:
        """The controlled vehicles (first = the ego)."""
        return list(self.env.unwrapped.controlled_vehicles)

    def _space(self):
        if self._observation == "none":
            return gym.spaces.Box(0.0, 1.0, (1,), dtype=np.float32)
        if self._observation == "rgb":
            return gym.spaces.Box(0, 255, (self.frame_size, self.frame_size, 3), dtype=np.uint8)
        return self.env.unwrapped.observation_space

    def _observe(self, obs):
        if self._observation == "none":
            return np.zeros(1, np.float32)
        if self._observation == "rgb":
            return render_frame(self)
        return obs

    def _check_action(self, action):
        n = len(self.env.unwrapped.controlled_vehicles)
        if n > 1:
            if not isinstance(action, tuple | list) or len(action) != n:
                raise ValueError(
                    f"action: expected a tuple of {n} arrays of shape (2,) "
                    f"(one per controlled vehicle), got {type(action).__name__}"
                )
            return tuple(self._check_one(a) for a in action)
        return self._check_one(action)

    @staticmethod
    def _check_one(a):
        arr = np.asarray(a, dtype=np.float32)
        if arr.shape != (2,):
            raise ValueError(
                f"action: expected shape (2,) [acceleration, steering] in [-1, 1], got {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action: expected finite values, got {arr.tolist()}")
        return arr

    def _terminated_ignoring_crash(self) -> bool:
        u = self.env.unwrapped
        saved = [v.crashed for v in u.controlled_vehicles]
        for v in u.controlled_vehicles:
            v.crashed = False
        try:
            return bool(u._is_terminated())
        finally:
            for v, c in zip(u.controlled_vehicles, saved, strict=True):
                v.crashed = c

    def _augment_info(self, info: dict, new: list[dict]) -> dict:
        info = dict(info)
        info["infractions"] = new
        info["tick"] = self.tick
        info["frame"] = -(-self.tick // self.frame_stride)
        info["crashed"] = any(v.crashed for v in self.env.unwrapped.controlled_vehicles)
        info["scenario"] = self.scenario_config
        return info

    def _setup_scene(self) -> None:
        u = self.env.unwrapped
        road = u.road
        rng = self._extra_rng
        if self.ego_on_ramp:
            self._put_ego_on_ramp()
        for v in u.controlled_vehicles:
            v.color = EGO_COLOR
        dests = self.spec_info.ego_destinations
        for v in u.controlled_vehicles:
            v.vlaad_destination = str(rng.choice(dests)) if dests else None
        if self.n_obstacles:
            self._add_obstacles(self.n_obstacles)
        if self.n_pedestrians and self.spec_info.crossings:
            self._add_pedestrians(self.n_pedestrians)
        for obj in list(road.vehicles) + list(road.objects):
            actor_id(road, obj)

    def _put_ego_on_ramp(self) -> None:
        u = self.env.unwrapped
        road, ego = u.road, u.vehicle
        lane_index = ("j", "k", 0)
        lane = road.network.get_lane(lane_index)
        s = float(self._extra_rng.uniform(0.35, 0.6) * lane.length)
        ego.position = lane.position(s, 0.0)
        ego.heading = lane.heading_at(s)
        ego.speed = float(self._extra_rng.uniform(18.0, 24.0))
        ego.on_state_update()
        road.vehicles = [
            v for v in road.vehicles if v is ego or np.linalg.norm(v.position - ego.position) > 15
        ]

    def _add_obstacles(self, n: int) -> None:
        from highway_env.vehicle.objects import Obstacle

        u = self.env.unwrapped
        road, ego = u.road, u.vehicle
        lanes = road.network.graph["0"]["1"]
        s0 = ego.lane.local_coordinates(ego.position)[0]
        rng = self._extra_rng
        for k in range(n):
            lane = lanes[int(rng.integers(len(lanes)))]
            s = s0 + 120.0 + 160.0 * k + float(rng.uniform(-30, 30))
            obj = Obstacle(road, lane.position(s, 0.0), lane.heading_at(s))
            obj.LENGTH, obj.WIDTH = 4.5, 2.0  # a stalled car-sized object
            road.objects.append(obj)

    def _add_pedestrians(self, per_crossing: int) -> None:
        u = self.env.unwrapped
        road = u.road
        rng = self._extra_rng
        for lane_index in self.spec_info.crossings:
            lane = road.network.get_lane(lane_index)
            s = max(1.0, lane.length - self.spec_info.crossing_offset)
            heading = lane.heading_at(s)
            normal = np.array([-math.sin(heading), math.cos(heading)])
            half = 2.0 * lane.width_at(s) + 2.0  # both directions plus the pavement
            for _ in range(per_crossing):
                start = lane.position(s, 0.0) - half * normal
                ped = Pedestrian(
                    road,
                    start,
                    normal,
                    span=2 * half,
                    walk_speed=float(rng.uniform(1.0, 1.8)),
                    wait_s=float(rng.uniform(1.0, 5.0)),
                    phase_s=float(rng.uniform(0.0, 8.0)),
                )
                road.objects.append(ped)

    def _collect_infractions(self) -> list[dict]:
        u = self.env.unwrapped
        road = u.road
        controlled = list(u.controlled_vehicles)
        new: list[dict] = []
        contacts = getattr(road, "contacts", [])
        # One infraction per (agent, partner) per step: both vehicles of a predicted overlap
        # (`impact`) crash in their own sub-step, so one contact can be logged as (a, b) and (b, a).
        seen: set[tuple[int, int | None]] = set()
        for _step, a, b in contacts:
            for agent, ego in enumerate(controlled):
                if (a is ego or b is ego) and b is not None:
                    other = b if a is ego else a
                    if (agent, id(other)) not in seen:
                        seen.add((agent, id(other)))
                        new.append(self._infraction(agent, ego, other))
                elif a is ego and (agent, None) not in seen:  # an unattributed partner
                    seen.add((agent, None))
                    new.append(self._infraction(agent, ego, None, unknown=True))
        road.contacts = []
        for agent, ego in enumerate(controlled):
            if ego.crashed:
                continue
            beyond = beyond_roadside(ego)
            if beyond is not None:
                ego.crashed = True  # the roadside (barrier, kerb) stops it
                new.append(self._infraction(agent, ego, None, beyond=beyond))
        self.infraction_log.extend(new)
        return new

    def _infraction(self, agent: int, ego, other, beyond: float = 0.0, unknown=False) -> dict:
        from highway_env.vehicle.kinematics import Vehicle

        u = self.env.unwrapped
        road = u.road
        earlier = any(e["agent"] == agent for e in self.infraction_log)
        base = {
            "tick": self.tick,
            "frame": -(-self.tick // self.frame_stride),
            "time_s": round(float(u.time), 4),
            "agent": agent,
            "ego_speed": round(float(ego.speed), 3),
            "ego_lane": str(tuple(ego.lane_index)) if ego.lane_index else None,
            "secondary": earlier,
            "scenario": self.scenario_config,
            "seed": self.last_seed,
        }
        if other is None and unknown:
            base.update(
                {
                    "type": "layout",
                    "other_id": None,
                    "other_class": "static.unknown",
                    "other_lane": None,
                    "rel_position": None,
                    "rel_heading_deg": None,
                    "other_speed": 0.0,
                    "message": f"Agent collided against an unidentified object at {ego.speed:.1f} m/s",
                }
            )
            return base
        if other is None:
            base.update(
                {
                    "type": "offroad",
                    "other_id": None,
                    "other_class": "static.roadside",
                    "other_lane": None,
                    "rel_position": None,
                    "rel_heading_deg": None,
                    "other_speed": 0.0,
                    "message": (
                        f"Agent left the road {beyond:.1f} m beyond the lane edge and hit the "
                        f"roadside at {ego.speed:.1f} m/s"
                    ),
                }
            )
            return base
        if isinstance(other, Pedestrian):
            kind = "pedestrian"
        elif isinstance(other, Vehicle):
            kind = "vehicle"
        else:
            kind = "layout"
        rel = ego_frame(ego.position, ego.heading, other.position)
        rel_h = math.degrees((other.heading - ego.heading + math.pi) % (2 * math.pi) - math.pi)
        oid, ocls = actor_id(road, other), actor_class(other)
        base.update(
            {
                "type": kind,
                "other_id": oid,
                "other_class": ocls,
                "other_lane": str(tuple(other.lane_index))
                if getattr(other, "lane_index", None)
                else None,
                "rel_position": [round(float(rel[0]), 2), round(float(rel[1]), 2)],
                "rel_heading_deg": round(rel_h, 1),
                "other_speed": round(float(other.speed), 3),
                "message": (
                    f"Agent collided against object with type={ocls} and id={oid} at "
                    f"x={rel[0]:+.1f} m (forward), y={rel[1]:+.1f} m (left), relative heading "
                    f"{rel_h:+.0f} deg; ego speed {ego.speed:.1f} m/s, other speed "
                    f"{other.speed:.1f} m/s"
                ),
            }
        )
        return base


class NullObservation:
    """A highway-env observation type that observes nothing: a constant ``(1,)`` float32 array.

    Skips highway-env's per-step observation (pandas-based Kinematics costs ~1/3 of a tick); set
    it as ``env.unwrapped.observation_type`` when only frames or privileged state are needed.
    """

    def __init__(self, env) -> None:
        self.env = env

    def space(self):
        """The ``(1,)`` Box the constant observation lives in."""
        return gym.spaces.Box(0.0, 1.0, (1,), dtype=np.float32)

    def observe(self):
        """The constant observation."""
        return np.zeros(1, np.float32)


def _check_arguments(spec, frame_size, controlled_vehicles, observation, duration_s) -> float:
    """Validate `CollideEnv`'s own arguments; return the episode length (default: the spec's)."""
    for name, value, lo, hi in (
        ("frame_size", frame_size, 16, 1024),
        ("controlled_vehicles", controlled_vehicles, 1, 16),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise ValueError(f"{name}: expected an int in [{lo}, {hi}], got {value!r}")
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation: expected one of {OBSERVATIONS}, got {observation!r}")
    duration_s = spec.duration_s if duration_s is None else float(duration_s)
    if not duration_s > 0:
        raise ValueError(f"duration_s: expected > 0 seconds, got {duration_s}")
    return duration_s


def _control_config(spec, rates, simulation_hz, controlled_vehicles, frame_size, duration_s):
    """highway-env config keys for our control, clocks, camera and episode length."""
    action = {
        "type": "ContinuousAction",
        "acceleration_range": [-5.0, 5.0],
        "steering_range": [-math.pi / 4, math.pi / 4],
    }
    obs_cfg = {"type": "Kinematics"}
    if controlled_vehicles > 1:
        action = {"type": "MultiAgentAction", "action_config": action}
        obs_cfg = {"type": "MultiAgentObservation", "observation_config": obs_cfg}
    return {
        "action": action,
        "observation": obs_cfg,
        "simulation_frequency": int(simulation_hz),
        "policy_frequency": int(rates.control_hz),
        "controlled_vehicles": controlled_vehicles,
        "screen_width": frame_size,
        "screen_height": frame_size,
        "scaling": frame_size / spec.view_m,
        "centering_position": [0.5, 0.5],
        "offscreen_rendering": True,
        "duration": duration_s,
    }


def _env_class(spec):
    path = spec.env_class or gym.spec(spec.env_id).entry_point
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def make_env(
    scenario: str,
    *,
    seed: int | None = None,
    frame_size: int = 128,
    rates: Rates | None = None,
    control_hz: float | None = None,
    simulation_hz: float = 20,
    controlled_vehicles: int = 1,
    observation: str = "kinematics",
    variant: int = 0,
    frame_hz: float | None = None,
    duration_s: float | None = None,
    terminate_on_collision: bool = True,
    **overrides,
) -> CollideEnv:
    """Build a scenario from `SCENARIOS` as a gymnasium env.

    Args:
        scenario: a `SCENARIOS` key (highway, highway-blocked, merge, roundabout, intersection).
        seed: used by the first `reset()` that passes no seed.
        frame_size: side of `render_frame` images in pixels.
        rates: the control and frame clocks (default `DEFAULT_RATES`: 20 Hz control as TF++ /
            the RiskToken, 4 Hz frames); or give them as ``control_hz`` / ``frame_hz``.
        control_hz: control ticks per second (policy frequency), instead of ``rates``.
        simulation_hz: physics sub-steps per second (highway-env's physics clock, not a `Rates`
            field); a whole multiple of the control rate.
        controlled_vehicles: > 1 gives highway-env's multi-agent mode (actions are tuples).
        observation: ``"kinematics"`` (highway-env's), ``"rgb"`` ((S, S, 3) uint8 frames) or
            ``"none"`` (a constant (1,) array: the fastest, for data collection).
        variant: scenario variant (density, lanes, pedestrians); see `ScenarioSpec.variants`.
        frame_hz: dataset frame rate, instead of ``rates``; ``info["frame"]`` counts frames at it.
        duration_s: episode time limit (default: the scenario's).
        terminate_on_collision: end the episode when a controlled vehicle crashes. Collection sets
            it False to keep recording the seconds after a collision.
        **overrides: highway-env config keys (unknown keys raise ValueError).

    Returns:
        A `CollideEnv`; actions are (2,) float32 [acceleration, steering] in [-1, 1].
    """
    return CollideEnv(
        scenario,
        variant=variant,
        seed=seed,
        frame_size=frame_size,
        rates=rates,
        control_hz=control_hz,
        simulation_hz=simulation_hz,
        frame_hz=frame_hz,
        controlled_vehicles=controlled_vehicles,
        observation=observation,
        duration_s=duration_s,
        terminate_on_collision=terminate_on_collision,
        **overrides,
    )
