"""The privileged expert (the PDM-Lite analogue) and degraded copies of it that fail naturally.

`PrivilegedExpert` reads the simulator state (every actor's position, speed, lane and route). It
drives with a *shadow* `IDMVehicle` (IDM longitudinal control + MOBIL lane changes, following the
ego's route) kept in sync with the ego, and, in urban scenes (intersection, roundabout) where plain
IDM crashes 40-60 % of the time, a privileged look-ahead: every ``check_every`` ticks it predicts
the ego's path along its route for each candidate speed cap (100 %, 50 %, 0 % of the lane's speed
limit) and every other actor's path along its own lane/route at constant speed (pedestrians along
their walk), and takes the fastest cap with no predicted overlap in the next ``lookahead_s``
seconds. The action is what the shadow commands, mapped to the env's continuous action.

```python
from vlaad_plugin.policies.expert import PrivilegedExpert
expert = PrivilegedExpert()
action = expert.act(env)                       # (2,) float32 [acceleration, steering] in [-1, 1]
wps = expert.plan(env, horizon_ticks=40, every=5)   # (8, 2) future ego positions, ego frame
lab = expert.label(env, horizon_ticks=40, every=5)  # {"waypoints", "target_speed", "action", ...}
```

Ego frame: x forward, y left, metres, origin at the ego's current position (`vlaad_plugin.sim.ego_frame`).
`plan` rolls the expert forward on a deep copy of the env, so the env itself is not advanced. The
expert's per-vehicle state (shadow driver, current speed cap) lives on the ego vehicle object, so
copies of the env carry their own copy and one expert object can drive many envs.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vlaad_plugin.sim.actors import Pedestrian
from vlaad_plugin.sim.env import NullObservation, ego_frame
from vlaad_plugin.strict import StrictConfig, check_bool, check_float

__all__ = ["PrivilegedExpert", "DegradedExpert", "DegradedConfig", "URBAN_SCENARIOS"]

URBAN_SCENARIOS = ("intersection", "roundabout")
_ACC_RANGE = 5.0  # m/s^2 at |action| = 1 (make_env's ContinuousAction)
_STEER_RANGE = math.pi / 4  # rad at |action| = 1


def _unwrapped(env):
    return env.unwrapped if hasattr(env, "unwrapped") else env


def _control_dt(u) -> float:
    return 1.0 / float(u.config["policy_frequency"])


class PrivilegedExpert:
    """Rule-based driver with privileged access to the simulator state.

    Args:
        lookahead: use the privileged look-ahead; None = only in `URBAN_SCENARIOS`.
        lookahead_s: prediction horizon of the look-ahead [s].
        check_every: ticks between look-ahead decisions (the cap is held in between).
        speed_caps: candidate caps as fractions of the lane speed limit, fastest first.
        cruise_speed: desired speed where the lane has no limit [m/s].
        target_horizon_s: `label`'s target speed is the planned speed this far ahead.
    """

    def __init__(
        self,
        *,
        lookahead: bool | None = None,
        lookahead_s: float = 2.5,
        check_every: int = 5,
        speed_caps: tuple[float, ...] = (1.0, 0.5, 0.0),
        cruise_speed: float = 25.0,
        target_horizon_s: float = 1.0,
    ) -> None:
        if not lookahead_s > 0:
            raise ValueError(f"lookahead_s: expected > 0 seconds, got {lookahead_s}")
        if isinstance(check_every, bool) or not isinstance(check_every, int) or check_every < 1:
            raise ValueError(f"check_every: expected an int >= 1 tick, got {check_every!r}")
        if not speed_caps or any(not 0 <= c <= 1 for c in speed_caps):
            raise ValueError(f"speed_caps: expected fractions in [0, 1], got {speed_caps!r}")
        self.lookahead = lookahead
        self.lookahead_s = float(lookahead_s)
        self.check_every = check_every
        self.speed_caps = tuple(float(c) for c in speed_caps)
        self.cruise_speed = float(cruise_speed)
        self.target_horizon_s = float(target_horizon_s)
        self.idm_overrides: dict[str, float] = {}

    # ------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Nothing to clear: the expert's state lives on each ego vehicle (see module docs)."""

    def __call__(self, env) -> np.ndarray:
        return self.act(env)

    def act(self, env, agent: int = 0) -> np.ndarray:
        """The expert's action for controlled vehicle ``agent``: (2,) float32 in [-1, 1]."""
        u = _unwrapped(env)
        ego = u.controlled_vehicles[agent]
        if ego.crashed:
            return np.array([-1.0, 0.0], np.float32)
        state = self._state(u, ego)
        if self._use_lookahead(env) and state["tick"] % self.check_every == 0:
            state["cap"] = self._choose_cap(u, ego, state["shadow"])
        state["tick"] += 1
        return self._shadow_action(u, ego, state)

    def plan(self, env, horizon_ticks: int, every: int = 5) -> np.ndarray:
        """Future ego positions under the expert, in the current ego frame.

        Rolls the expert forward on a deep copy of the env for ``horizon_ticks`` control ticks and
        records the ego position after every ``every`` ticks.

        Returns:
            (horizon_ticks // every, 2) float32 [x forward, y left] in metres.
        """
        return self.label(env, horizon_ticks=horizon_ticks, every=every)["waypoints"]

    def target_speed(self, env, agent: int = 0) -> float:
        """The speed the expert will drive ``target_horizon_s`` from now [m/s] (one rollout)."""
        ticks = max(1, round(self.target_horizon_s / _control_dt(_unwrapped(env))))
        return self.label(env, horizon_ticks=ticks, every=ticks, agent=agent)["target_speed"]

    def label(self, env, horizon_ticks: int = 40, every: int = 5, agent: int = 0) -> dict:
        """Everything an imitation learner needs for the current state, from one rollout.

        Returns:
            dict with ``waypoints`` (n, 2) float32 ego-frame positions every ``every`` ticks,
            ``speeds`` (n,) float32 planned speeds at those points, ``target_speed`` (float,
            planned speed ``target_horizon_s`` ahead, m/s), ``action`` (2,) float32 (the expert's
            action now, without advancing the env), and ``crashed`` (the rollout crashed).
        """
        for name, value in (("horizon_ticks", horizon_ticks), ("every", every)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if every > horizon_ticks:
            raise ValueError(f"every ({every}) must be <= horizon_ticks ({horizon_ticks})")
        u = _unwrapped(env)
        sim = copy.deepcopy(u)
        _silence_observation(sim)
        ego0 = u.controlled_vehicles[agent]
        origin, heading = ego0.position.copy(), float(ego0.heading)
        dt = _control_dt(u)
        target_tick = max(1, round(self.target_horizon_s / dt))
        n_agents = len(sim.controlled_vehicles)
        points, speeds, first_action = [], [], None
        target_speed = float(ego0.speed)
        crashed = False
        lookahead = self._use_lookahead(env)
        for t in range(1, horizon_ticks + 1):
            actions = []
            for k in range(n_agents):
                ego_k = sim.controlled_vehicles[k]
                state = self._state(sim, ego_k)
                if ego_k.crashed:
                    actions.append(np.array([-1.0, 0.0], np.float32))
                    continue
                if lookahead and state["tick"] % self.check_every == 0:
                    state["cap"] = self._choose_cap(sim, ego_k, state["shadow"])
                state["tick"] += 1
                actions.append(self._shadow_action(sim, ego_k, state))
            if first_action is None:
                first_action = actions[agent]
            sim.step(tuple(actions) if n_agents > 1 else actions[0])
            ego = sim.controlled_vehicles[agent]
            crashed = crashed or bool(ego.crashed)
            if t == target_tick:
                target_speed = float(ego.speed)
            if t % every == 0:
                points.append(ego.position.copy())
                speeds.append(float(ego.speed))
        if horizon_ticks < target_tick:
            target_speed = speeds[-1] if speeds else float(ego0.speed)
        wps = ego_frame(origin, heading, np.asarray(points)).astype(np.float32)
        return {
            "waypoints": wps.reshape(-1, 2),
            "speeds": np.asarray(speeds, np.float32),
            "target_speed": max(0.0, target_speed),
            "action": np.asarray(first_action, np.float32),
            "crashed": crashed,
        }

    # ------------------------------------------------------------------ internals
    def _use_lookahead(self, env) -> bool:
        if self.lookahead is not None:
            return bool(self.lookahead)
        return getattr(env, "scenario", None) in URBAN_SCENARIOS

    def _state(self, u, ego) -> dict:
        # One slot per expert object, so several experts (e.g. a degraded driver and its careful
        # twin) can drive the same vehicle without resetting each other's shadow driver.
        slots = getattr(ego, "vlaad_expert", None)
        if not isinstance(slots, dict) or "owner" in slots:
            slots = {}
            ego.vlaad_expert = slots
        state = slots.get(id(self))
        if state is None:
            state = {"shadow": self._make_shadow(ego), "cap": 1.0, "tick": 0}
            slots[id(self)] = state
        return state

    def _make_shadow(self, ego):
        # highway-env imports pygame: `vlaad_plugin.sim.env` must set SDL's variables first.
        from highway_env.vehicle.behavior import IDMVehicle

        sh = IDMVehicle(ego.road, ego.position.copy(), heading=ego.heading, speed=ego.speed)
        dest = getattr(ego, "vlaad_destination", None)
        if dest:
            sh.plan_route_to(dest)
        for name, value in self.idm_overrides.items():
            setattr(sh, name, value)
        sh.vlaad_base_speed = self._base_speed(ego)
        return sh

    def _base_speed(self, ego) -> float:
        limit = getattr(ego.lane, "speed_limit", None) if ego.lane is not None else None
        return float(limit) if limit else self.cruise_speed

    def _sync(self, sh, ego) -> None:
        sh.road = ego.road
        sh.position = ego.position.copy()
        sh.heading = float(ego.heading)
        sh.speed = float(ego.speed)
        sh.lane_index = ego.lane_index
        sh.lane = ego.lane
        sh.crashed = False

    def _shadow_action(self, u, ego, state) -> np.ndarray:
        sh = state["shadow"]
        self._sync(sh, ego)
        sh.timer += _control_dt(u)
        base = sh.vlaad_base_speed = (
            self._base_speed(ego) if ego.lane is not None else sh.vlaad_base_speed
        )
        sh.target_speed = base * state["cap"]
        vehicles = u.road.vehicles
        try:
            idx = next(i for i, v in enumerate(vehicles) if v is ego)
        except StopIteration:
            idx = None
        if idx is not None:
            vehicles[idx] = sh  # the shadow must not see the ego as its own front vehicle
        try:
            sh.act()
        finally:
            if idx is not None:
                vehicles[idx] = ego
        acc = float(sh.action["acceleration"])
        steer = float(sh.action["steering"])
        return np.clip(np.array([acc / _ACC_RANGE, steer / _STEER_RANGE], np.float32), -1.0, 1.0)

    def _choose_cap(self, u, ego, sh) -> float:
        """The fastest speed cap whose predicted path overlaps nobody within the horizon."""
        self._sync(sh, ego)
        dt = 0.25
        times = np.arange(dt, self.lookahead_s + 1e-9, dt)  # (T,)
        others = self._predict_others(u, ego, times)
        if not others:
            return self.speed_caps[0]
        base = self._base_speed(ego)
        best_cap, best_t = self.speed_caps[-1], -1.0
        for cap in self.speed_caps:
            pts, heads = self._ego_path(u, sh, ego, times, cap * base)
            t_conf = _first_conflict(pts, heads, ego, others, times)
            if t_conf is None:
                return cap
            if t_conf > best_t:
                best_cap, best_t = cap, t_conf
        return best_cap

    def _ego_path(self, u, sh, ego, times, v_target):
        v, dist, dists = float(ego.speed), 0.0, []
        prev = 0.0
        for t in times:
            step = t - prev
            prev = t
            acc = 2.0 if v < v_target else (-5.0 if v_target <= 0.1 else -3.0)
            v_new = min(v_target, v + acc * step) if acc > 0 else max(v_target, v + acc * step)
            dist += 0.5 * (v + v_new) * step
            v = v_new
            dists.append(dist)
        lane_index = sh.target_lane_index or ego.lane_index
        return _along_route(u.road.network, lane_index, sh.route, ego.position, np.asarray(dists))

    def _predict_others(self, u, ego, times):
        out = []
        reach = 15.0 + (float(ego.speed) + 15.0) * float(times[-1])
        for obj in list(u.road.vehicles) + list(u.road.objects):
            if obj is ego or getattr(obj, "solid", True) is False:
                continue
            d = obj.position - ego.position
            if float(np.hypot(d[0], d[1])) > reach:
                continue
            rel_h = abs((obj.heading - ego.heading + math.pi) % (2 * math.pi) - math.pi)
            ahead = d[0] * math.cos(ego.heading) + d[1] * math.sin(ego.heading)
            if ahead < -1.0 and rel_h < math.radians(35):
                continue  # a follower in our direction: it must keep its distance from us
            if isinstance(obj, Pedestrian):
                moving = obj.wait_left <= 0 and not obj.crashed
                vel = obj.sign * obj.axis * obj.walk_speed if moving else np.zeros(2)
                pts = obj.position[None, :] + vel[None, :] * times[:, None]
                heads = np.full(len(times), obj.heading)
                size = (1.0, 1.0)
            elif (
                getattr(obj, "lane_index", None) is not None and obj.speed > 0.5 and not obj.crashed
            ):
                dists = float(obj.speed) * times
                route = getattr(obj, "route", None)
                lane_index = getattr(obj, "target_lane_index", None) or obj.lane_index
                pts, heads = _along_route(u.road.network, lane_index, route, obj.position, dists)
                size = (obj.LENGTH, obj.WIDTH)
            else:  # parked, crashed or static
                pts = np.repeat(obj.position[None, :], len(times), axis=0)
                heads = np.full(len(times), obj.heading)
                size = (obj.LENGTH, obj.WIDTH)
            out.append((pts, heads, size))
        return out


def _along_route(network, lane_index, route, position, dists):
    """Positions and headings ``dists`` metres ahead along a lane and the route after it."""
    route = list(route) if route else None
    lane = network.get_lane(lane_index)
    s0 = lane.local_coordinates(position)[0]
    pts, heads = [], []
    offset = 0.0  # distance from the start of `lane` to s0 along the path
    idx = lane_index
    for d in dists:
        s = s0 + d - offset
        guard = 0
        while s > lane.length and guard < 8:
            guard += 1
            nxt = network.next_lane(idx, route=route, position=lane.position(lane.length, 0.0))
            if nxt == idx:
                break
            s -= lane.length
            offset += lane.length
            idx, lane = nxt, network.get_lane(nxt)
        pts.append(lane.position(s, 0.0))
        heads.append(lane.heading_at(s))
    return np.asarray(pts, np.float64), np.asarray(heads, np.float64)


def _first_conflict(pts, heads, ego, others, times, margin_long=2.0, margin_lat=1.0):
    """Earliest time at which the ego's box (inflated by the margins) overlaps another's."""
    half_l, half_w = ego.LENGTH / 2 + margin_long, ego.WIDTH / 2 + margin_lat
    c, s = np.cos(heads), np.sin(heads)  # (T,)
    first = None
    for o_pts, _o_heads, (o_len, o_wid) in others:
        d = o_pts - pts  # (T, 2)
        lon = np.abs(d[:, 0] * c + d[:, 1] * s)
        lat = np.abs(-d[:, 0] * s + d[:, 1] * c)
        r = 0.5 * max(o_len, o_wid)  # the other's extent, orientation-free
        hit = (lon < half_l + r) & (lat < half_w + 0.5 * min(o_len, o_wid))
        if hit.any():
            t = float(times[int(np.argmax(hit))])
            first = t if first is None else min(first, t)
    return first


def _silence_observation(u) -> None:
    u.observation_type = NullObservation(u)


@dataclass(frozen=True)
class DegradedConfig(StrictConfig):
    """How a `DegradedExpert` fails.

    Attributes:
        reaction_delay_s: throttle/brake commands reach the car this late [s] (rounded to
            control ticks); steering is not delayed.
        grace_s: drive like the full expert for this long after reset, so failures happen with
            enough history before them to cut a clip.
        distraction_rate_hz: rate of distraction onsets; while distracted the driver ignores
            the traffic ahead and presses the throttle (rear-ends, red-light-like runs into
            crossing traffic and pedestrians).
        distraction_s: (min, max) duration of a distraction [s].
        drift_share: fraction of distractions in which the steering is also frozen (the car
            drifts out of its lane: side-swipes, off-road).
        steer_noise: std of a slow (Ornstein-Uhlenbeck) steering drift, action units.
        accel_noise: std of white acceleration noise, action units.
        time_wanted: IDM time headway [s] (the expert's is 1.5): tailgating.
        distance_wanted: IDM jam distance [m].
        lane_change_politeness: MOBIL's acceptable braking imposed on others [m/s^2] (higher =
            ruder lane changes).
        lookahead: keep the expert's privileged look-ahead (False makes urban scenes dangerous).
    """

    reaction_delay_s: float = 0.5
    grace_s: float = 3.0
    distraction_rate_hz: float = 0.2
    distraction_s: tuple[float, float] = (1.5, 4.0)
    drift_share: float = 0.1
    steer_noise: float = 0.005
    accel_noise: float = 0.1
    time_wanted: float = 0.6
    distance_wanted: float = 2.0
    lane_change_politeness: float = 6.0
    lookahead: bool = False

    def __post_init__(self) -> None:
        bounds = (
            ("reaction_delay_s", 10.0),
            ("grace_s", 3600.0),
            ("distraction_rate_hz", 10.0),
            ("drift_share", 1.0),
            ("steer_noise", 1.0),
            ("accel_noise", 1.0),
            ("time_wanted", 10.0),
            ("distance_wanted", 50.0),
            ("lane_change_politeness", 100.0),
        )
        for name, hi in bounds:
            check_float(self, name, minimum=0.0, maximum=hi)
        check_bool(self, "lookahead")
        if isinstance(self.distraction_s, list):
            object.__setattr__(self, "distraction_s", tuple(self.distraction_s))
        lo, hi = self.distraction_s
        if not 0 < lo <= hi:
            raise ValueError(
                f"DegradedConfig.distraction_s: expected 0 < min <= max, got {self.distraction_s}"
            )


class DegradedExpert:
    """The expert with human-like failure modes: late reactions, distraction, drift, tailgating.

    It is the failing agent of the collection before an imitation-learned policy exists; any
    ``agent(env) -> action`` callable can take its place. Deterministic given ``seed``.

    Args:
        config: the failure modes.
        seed: seed of its own noise stream (`reset` re-seeds it).
    """

    def __init__(self, config: DegradedConfig | None = None, *, seed: int = 0) -> None:
        self.config = config or DegradedConfig()
        self.expert = PrivilegedExpert(lookahead=self.config.lookahead)
        self.careful = PrivilegedExpert()  # drives the grace period
        self.expert.idm_overrides = {
            "TIME_WANTED": self.config.time_wanted,
            "DISTANCE_WANTED": self.config.distance_wanted,
            "LANE_CHANGE_MAX_BRAKING_IMPOSED": self.config.lane_change_politeness,
        }
        self.seed = int(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Clear the delay line and distraction state; optionally re-seed."""
        if seed is not None:
            self.seed = int(seed)
        self.rng = np.random.default_rng([self.seed, 104729])
        self.queue: deque = deque()
        self.distracted_ticks = 0
        self.frozen_steer = False
        self.drift = 0.0
        self.last = np.zeros(2, np.float32)

    def __call__(self, env) -> np.ndarray:
        return self.act(env)

    def act(self, env, agent: int = 0) -> np.ndarray:
        """(2,) float32 action in [-1, 1] for controlled vehicle ``agent``."""
        cfg, rng = self.config, self.rng
        u = _unwrapped(env)
        dt = _control_dt(u)
        careful = self.careful.act(env, agent)  # keeps its state warm for the hand-over
        action = self.expert.act(env, agent).astype(np.float32)
        if u.time < cfg.grace_s:
            self.last = careful.astype(np.float32)
            return self.last.copy()
        self.drift += -self.drift * dt / 2.0 + cfg.steer_noise * math.sqrt(dt) * float(rng.normal())
        action[1] += self.drift
        action[0] += cfg.accel_noise * float(rng.normal())
        if self.distracted_ticks == 0 and rng.random() < cfg.distraction_rate_hz * dt:
            self.distracted_ticks = int(rng.uniform(*cfg.distraction_s) / dt)
            self.frozen_steer = bool(rng.random() < cfg.drift_share)
        if self.distracted_ticks > 0:
            self.distracted_ticks -= 1
            steer = self.last[1] if self.frozen_steer else action[1]
            action = np.array([0.5, steer], np.float32)
        # Late reactions on the pedals only: delaying the steering feedback too makes lane keeping
        # oscillate off the road, which would turn every failure into an off-road one.
        self.queue.append(float(action[0]))
        delay_ticks = int(round(cfg.reaction_delay_s / dt))
        acc = self.queue.popleft() if len(self.queue) > delay_ticks else float(self.last[0])
        self.last = np.clip(np.array([acc, action[1]], np.float32), -1.0, 1.0)
        return self.last.copy()
