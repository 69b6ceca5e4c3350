"""The oracle's brake model: would the ego still touch anybody, or hit the roadside, if it
applied its controls for a while and then braked as hard as the env allows?

`vlaad_plugin.sim.oracle` documents the model (``OracleConfig(model="brake")``) and calls
`brake_ttc`; this module is its arithmetic. The ego's path is integrated with highway-env's
kinematic bicycle (`Vehicle.step`) at the simulation rate; the others move at constant velocity
or along their routes (``config.actors``), the ego's followers left out; boxes are tested at
every sub-step, the roadside at every control tick (``config.roadside``). While braking the
steering is held, or steered by highway-env's own lane keeping (``config.brake_steering``).
With ``config.escape="brake_or_cruise"`` a second way out is tried when braking fails: the
speed held in lane after the proposal (the later contact of the two counts).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle

from vlaad_plugin.sim.actors import distance, others
from vlaad_plugin.sim.env import past_lane_edge

__all__ = ["brake_ttc"]


def brake_ttc(u: Any, ego: Any, config: Any, controls: dict | None) -> float:
    """The brake model's time to collision (`vlaad_plugin.sim.oracle`'s docstring): the
    controls (the proposal, or the last ones applied when None) for ``config.takeover_ticks``
    control ticks, then full braking (steering held or in lane); with ``config.escape=
    "brake_or_cruise"`` the later contact of that path and of the same controls followed by
    the speed held in lane; ``config`` an `OracleConfig`."""
    if ego.crashed:
        return 0.0
    controls = dict(ego.action) if controls is None else controls
    ttc = _escape_ttc(u, ego, config, controls, "brake")
    if config.escape == "brake_or_cruise" and ttc != math.inf:
        ttc = max(ttc, _escape_ttc(u, ego, config, controls, "cruise"))
    return ttc


def _escape_ttc(u: Any, ego: Any, config: Any, controls: dict, after: str) -> float:
    """The first contact (seconds; inf: none within ``config.horizon_s``) of the ego's path
    with ``controls`` for the hold, then ``after``: ``"brake"`` (full braking to a standstill,
    never reversing, steering by ``config.brake_steering``) or ``"cruise"`` (the speed held,
    steered by highway-env's lane keeping)."""
    sim_hz = float(u.config["simulation_frequency"])
    per_tick = max(1, int(sim_hz // float(u.config["policy_frequency"])))
    hold = per_tick * (
        config.period_ticks if config.takeover_ticks is None else config.takeover_ticks
    )
    brake = float(np.max(np.abs(u.config.get("action", {}).get("acceleration_range", (-5, 5)))))
    steps = int(round(config.horizon_s * sim_hz))
    dt = 1.0 / sim_hz
    in_lane = after == "cruise" or config.brake_steering == "lane"
    # The ego's path, highway-env's kinematic bicycle (`Vehicle.step`); after the hold the
    # steering is held, or highway-env's lane keeping steers.
    beta = math.atan(0.5 * math.tan(float(controls["steering"])))
    x, y = (float(c) for c in ego.position)
    heading, speed = float(ego.heading), float(ego.speed)
    keeper = None
    path = np.empty((steps + 1, 3))  # (K + 1, [x, y, heading]) world, at t = k dt
    path[0] = x, y, heading
    for k in range(steps):
        if k >= hold and in_lane and speed != 0.0:  # standing: no path
            keeper = _lane_keeper(u, keeper, x, y, heading, speed)
            beta = math.atan(0.5 * math.tan(_keep_lane(u, keeper)))
        x += speed * math.cos(heading + beta) * dt
        y += speed * math.sin(heading + beta) * dt
        heading += speed * math.sin(beta) / (float(ego.LENGTH) / 2) * dt
        if k < hold:
            speed += float(controls["acceleration"]) * dt
        elif after == "brake":  # full braking to a standstill (never reversing)
            speed = max(speed - brake * dt, 0.0) if speed >= 0 else min(speed + brake * dt, 0.0)
        path[k + 1] = x, y, heading
    first = _first_overlap(ego, others(u.road, ego), path, dt, config)
    roadside = _first_beyond_roadside(u, ego, path[:first], per_tick, config.roadside)
    first = min(first, steps + 1 if roadside is None else roadside)
    return float(first * dt) if first <= steps else math.inf


def _lane_keeper(u: Any, keeper: Any, x: float, y: float, heading: float, speed: float) -> Any:
    """A highway-env `ControlledVehicle` at the predicted pose, off the road's vehicle list: made
    at the brake's start on the lane closest to that pose (`Vehicle`'s own choice), then moved
    along the path, switching lanes at a lane's end as highway-env's drivers do (`follow_road`:
    no route, the next lane closest to the path)."""
    if keeper is None:
        return ControlledVehicle(u.road, np.array([x, y]), heading, speed)
    keeper.position = np.array([x, y])
    keeper.heading, keeper.speed = heading, speed
    keeper.follow_road()
    return keeper


def _keep_lane(u: Any, keeper: Any) -> float:
    """highway-env's lane-keeping steering angle for ``keeper`` (`steering_control`), within the
    steering range of the env's continuous actions (radians)."""
    low, high = u.action_type.steering_range
    return float(np.clip(keeper.steering_control(keeper.target_lane_index), low, high))


def _first_overlap(ego: Any, actors: list[Any], path: np.ndarray, dt: float, config: Any) -> int:
    """The first sample of the ego's ``path`` ((K + 1, 3) world x, y, heading, every ``dt``)
    at which its box overlaps an actor's on the actor's predicted path (``config.actors``),
    followers left out; K + 1: none."""
    steps = len(path) - 1
    if config.actors == "route":
        actors = [a for a in actors if distance(a, ego) <= config.radius_m]
    if not actors:
        return steps + 1
    times = np.arange(steps + 1) * dt  # (K + 1,)
    paths = np.stack([_actor_path(a, times, config.actors) for a in actors], 1)  # (K + 1, N, 3)
    length = np.array([float(a.LENGTH) for a in actors])
    width = np.array([float(a.WIDTH) for a in actors])
    d = paths[..., :2] - path[:, None, :2]  # (K + 1, N, 2) ego to actor, world
    c, s = np.cos(path[:, 2])[:, None], np.sin(path[:, 2])[:, None]  # (K + 1, 1)
    along = d[..., 0] * c + d[..., 1] * s  # (K + 1, N) in the ego's frame of that moment
    across = d[..., 1] * c - d[..., 0] * s
    rel = paths[..., 2] - path[:, 2:3]  # (K + 1, N)
    ac, as_ = np.abs(np.cos(rel)), np.abs(np.sin(rel))
    overlap = (np.abs(along) < float(ego.LENGTH) / 2 + ac * length / 2 + as_ * width / 2) & (
        np.abs(across) < float(ego.WIDTH) / 2 + as_ * length / 2 + ac * width / 2
    )  # (K + 1, N)
    follower = (along[0] < 0.0) & (np.cos(rel[0]) > math.cos(math.pi / 4))  # (N,) behind, our way
    hit = np.flatnonzero(overlap[:, ~follower].any(axis=1))
    return int(hit[0]) if hit.size else steps + 1


def _actor_path(actor: Any, times: np.ndarray, mode: str) -> np.ndarray:
    """(K + 1, 3) world x, y, heading of ``actor`` at ``times`` (``times[0] = 0``: now): at
    constant velocity, or (``"route"``) along its planned route at constant speed where it
    has one (highway-env's ``predict_trajectory_constant_speed``; lane centres after now)."""
    position = np.asarray(actor.position, dtype=np.float64)
    heading, speed = float(actor.heading), float(actor.speed)
    predict = getattr(actor, "predict_trajectory_constant_speed", None)
    if mode == "route" and predict is not None:
        try:
            positions, headings = predict(times[1:])
        except (IndexError, KeyError, ValueError):  # highway-env's route lookup on some ids
            pass
        else:
            out = np.empty((len(times), 3))
            out[0] = *position, heading
            out[1:, :2] = np.asarray(positions, dtype=np.float64)
            out[1:, 2] = np.asarray(headings, dtype=np.float64)
            return out
    velocity = speed * np.array([math.cos(heading), math.sin(heading)])
    out = np.empty((len(times), 3))
    out[:, :2] = position + times[:, None] * velocity
    out[:, 2] = heading
    return out


def _first_beyond_roadside(
    u: Any, ego: Any, path: np.ndarray, every: int, lanes: str = "segment"
) -> int | None:
    """The first sample (every ``every``-th of ``path``, (K, 3) world x, y, heading) past the
    roadside by the env's rule (`vlaad_plugin.sim.env.past_lane_edge`), None if none.

    ``lanes="segment"``: the point lies beyond every lane of the ego's current road segment,
    more than the margin past its edge and within its length (past a lane's end is an exit).
    ``lanes="closest"``: beyond the network's lane closest to the pose (heading included), the
    lane `CollideEnv`'s check would read for a vehicle there (`Vehicle.on_state_update`).
    """
    network = u.road.network
    if lanes == "closest":
        for k in range(0, len(path), every):
            lane = network.get_lane(network.get_closest_lane_index(path[k, :2], path[k, 2]))
            if past_lane_edge(lane, path[k, :2]) is not None:
                return k
        return None
    index = getattr(ego, "lane_index", None)
    if index is None:
        return None
    start, end, _ = index
    segment = list(network.graph[start][end])
    for k in range(0, len(path), every):
        if all(past_lane_edge(lane, path[k, :2]) is not None for lane in segment):
            return k
    return None
