"""Navigation inputs of a driving policy: the route's command and its target point.

Both are read from the simulator the way TF++ reads them from its route planner, and both are
shared by training data (demonstrations, DAgger states) and the closed-loop agents, so a policy
sees the same inputs in training and in evaluation.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from vlaad_plugin.sim.env import ego_frame

__all__ = ["TARGET_DISTANCE_M", "navigation_command", "route_target_point"]

TARGET_DISTANCE_M = 20.0


def navigation_command(env) -> int:
    """The TF++-style navigation command of the ego: 0 follow the road, ``1 + i`` for the
    scenario's i-th ego destination (intersection / roundabout exits), constant per episode."""
    spec = getattr(env, "spec_info", None)
    dests = tuple(getattr(spec, "ego_destinations", None) or ())
    dest = getattr(env.unwrapped.vehicle, "vlaad_destination", None)
    if not dests or dest is None:
        return 0
    return 1 + dests.index(dest)


def _nav_route(u, ego, lane_index) -> list:
    """The ego's planned route to its destination (cached on the vehicle; [] without one)."""
    route = getattr(ego, "vlaad_nav_route", None)
    if route is None:
        route = []
        dest = getattr(ego, "vlaad_destination", None)
        if dest:
            nav = IDMVehicle(u.road, ego.position.copy(), heading=ego.heading, speed=ego.speed)
            nav.lane_index = lane_index
            nav.plan_route_to(dest)
            route = list(nav.route or [])
        ego.vlaad_nav_route = route
    return route


def route_target_point(env, distance_m: float = TARGET_DISTANCE_M) -> np.ndarray:
    """The navigation target point: ``distance_m`` ahead along the ego's route, in the ego frame.

    TF++'s target point comes from the route planner; here the route is the ego's current lane
    followed through the road network towards its destination (``vlaad_destination``: the
    intersection / roundabout exit), or straight on where it has none. It carries the route's
    geometry (curves, the exit to take), not the traffic: lane changes and speed remain the
    policy's decisions.

    Returns:
        (2,) float32 [x forward, y left] metres.
    """
    u = env.unwrapped
    ego = u.vehicle
    net = u.road.network
    lane_index = ego.lane_index or net.get_closest_lane_index(ego.position, ego.heading)
    route = _nav_route(u, ego, lane_index)
    # The remaining route from the current road on (next_lane expects it to start there).
    roads = [r[:2] for r in route]
    route = route[roads.index(lane_index[:2]) :] if lane_index[:2] in roads else []
    lane = net.get_lane(lane_index)
    s_pos, _ = lane.local_coordinates(ego.position)
    remaining, idx = float(distance_m), lane_index
    point = None
    rng = np.random.RandomState(0)  # next_lane draws among branches only without a route
    for _ in range(12):
        lane = net.get_lane(idx)
        if s_pos + remaining <= lane.length:
            point = lane.position(s_pos + remaining, 0.0)
            break
        remaining -= max(0.0, lane.length - s_pos)
        end = lane.position(lane.length, 0.0)
        roads = [r[:2] for r in route]
        ahead = route[roads.index(idx[:2]) :] if idx[:2] in roads else None
        try:
            nxt = net.next_lane(
                idx, route=list(ahead) if ahead else None, position=end, np_random=rng
            )
        except (KeyError, ValueError, IndexError):
            nxt = None
        if nxt is None or nxt == idx:
            point = lane.position(lane.length + remaining, 0.0)
            break
        idx, s_pos = nxt, 0.0
    if point is None:
        point = net.get_lane(idx).position(s_pos + remaining, 0.0)
    return ego_frame(ego.position, ego.heading, np.asarray(point)).astype(np.float32)
