"""Route completion measured along the planned route, as CARLA does.

A route's **plan** is the chain of roads (``(from, to)`` edges of highway-env's road network)
from the ego's start to the route's goal, with the goal a point on the last road. The ego's
**progress** is the arc length of its projection onto the plan: on which planned road it is
(any of that road's lanes, so lane changes are free) and how far along it. Progress never
decreases (the best point reached counts), and it only grows while the ego is *on* the plan: an
ego that takes another exit, leaves the road or drives the wrong way gains nothing more, and
`RouteProgress.off_route_ticks` says how long it has been off.

Goals (`RouteGoal`, one per scenario in ``routes.ROUTE_GOALS``):

- ``"ahead"``: ``metres`` along the ego's road from its start (straight motorways);
- ``"road"``: ``metres`` along a named road ``road = (from, to)`` (merge: 40 m into the road
  after the ramp barrier, i.e. x = 350);
- ``"exit"``: ``metres`` from the start of the last road of the ego's planned path to its
  destination (``vlaad_destination``: the intersection / roundabout exit it was told to take),
  continuing onto the road beyond when ``metres`` is longer than that road.

Lengths on a road are measured on its first lane and every lane's position is scaled to it
(the lanes of a roundabout's ring have different radii), so progress is one number per road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaad_plugin.strict import StrictConfig, check_choice, check_float

__all__ = [
    "GOAL_KINDS",
    "LATERAL_TOLERANCE_M",
    "RouteGoal",
    "RoutePlan",
    "RouteProgress",
    "plan_route",
]

GOAL_KINDS = ("ahead", "road", "exit")
# How far beyond a lane's half width (and its two ends) the ego still counts as on it: the
# ego's reference point sways through a lane change and across a junction's lane seams.
LATERAL_TOLERANCE_M = 1.5
_END_TOLERANCE_M = 2.0
_MAX_EDGES = 64  # a plan longer than this is a road-network bug, not a route


@dataclass(frozen=True)
class RouteGoal(StrictConfig):
    """Where a scenario's routes end (see the module docstring for the kinds).

    Attributes:
        kind: ``"ahead"``, ``"road"`` or ``"exit"``.
        metres: distance along the goal's road (> 0).
        road: ``(from, to)`` of the goal's road for kind ``"road"`` (None otherwise).
    """

    kind: str
    metres: float
    road: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        check_choice(self, "kind", GOAL_KINDS)
        check_float(self, "metres", minimum=0.0, inclusive=False)
        if self.road is not None:
            road = tuple(str(n) for n in self.road)
            if len(road) != 2:
                raise ValueError(f"RouteGoal.road: expected (from, to), got {self.road!r}")
            object.__setattr__(self, "road", road)
        if (self.kind == "road") != (self.road is not None):
            raise ValueError(
                f"RouteGoal.road: expected a (from, to) road exactly when kind is 'road', got "
                f"kind {self.kind!r} and road {self.road!r}"
            )


@dataclass(frozen=True)
class RoutePlan:
    """The planned roads from the ego's start to the goal.

    Attributes:
        edges: the planned roads ``(from, to)`` in driving order.
        lengths: each road's length (its first lane), metres.
        start_s: the start's position along ``edges[0]``.
        goal_s: the goal's position along ``edges[-1]``.
    """

    edges: tuple[tuple[str, str], ...]
    lengths: tuple[float, ...]
    start_s: float
    goal_s: float

    @property
    def length_m(self) -> float:
        """Metres from the start to the goal along the plan."""
        return float(sum(self.lengths[:-1]) + self.goal_s - self.start_s)

    def offset(self, index: int, s: float) -> float:
        """Progress (metres from the start) of position ``s`` along ``edges[index]``."""
        return float(sum(self.lengths[:index]) + s - self.start_s)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (for an episode record)."""
        return {
            "edges": [list(e) for e in self.edges],
            "length_m": round(self.length_m, 3),
            "start_s": round(self.start_s, 3),
            "goal_s": round(self.goal_s, 3),
        }


def _lanes(net, edge: tuple[str, str]) -> list:
    return list(net.graph[edge[0]][edge[1]])


def _road_s(net, edge: tuple[str, str], lane, s: float) -> float:
    """``s`` on ``lane`` scaled to the road's first lane."""
    ref = float(_lanes(net, edge)[0].length)
    return s * ref / float(lane.length) if lane.length > 0 else 0.0


def _extend(net, edges: list[tuple[str, str]], remaining: float) -> tuple[list, float]:
    """Follow the road beyond ``edges[-1]`` until ``remaining`` metres past its end fit."""
    visited = {n for e in edges for n in e}
    while remaining > float(_lanes(net, edges[-1])[0].length) + 1e-9:
        remaining -= float(_lanes(net, edges[-1])[0].length)
        node = edges[-1][1]
        onward = sorted(n for n in net.graph.get(node, {}) if n not in visited)
        if not onward or len(edges) >= _MAX_EDGES:
            raise ValueError(
                f"route goal lies {remaining:.1f} m beyond the end of road {edges[-1]} and the "
                "road does not go on there; shorten the goal's metres"
            )
        edges.append((node, onward[0]))
        visited.add(onward[0])
    return edges, remaining


def _path(net, start: tuple[str, str], node: str) -> list[tuple[str, str]]:
    """``start`` and the roads of the shortest path from its end to ``node``."""
    if start[1] == node:
        return [start]
    nodes = net.shortest_path(start[1], node)
    if not nodes:
        raise ValueError(f"no road from {start} to node {node!r} in this road network")
    return [start] + [(nodes[i], nodes[i + 1]) for i in range(len(nodes) - 1)]


def plan_route(env: Any, goal: RouteGoal) -> RoutePlan:
    """The plan of the episode ``env`` was just reset to (the ego's start to ``goal``)."""
    u = env.unwrapped
    ego, net = u.vehicle, u.road.network
    lane_index = ego.lane_index or net.get_closest_lane_index(ego.position, ego.heading)
    start = (str(lane_index[0]), str(lane_index[1]))
    lane = net.get_lane(lane_index)
    start_s = max(0.0, _road_s(net, start, lane, float(lane.local_coordinates(ego.position)[0])))
    if goal.kind == "ahead":
        edges, goal_s = _extend(net, [start], start_s + goal.metres)
    elif goal.kind == "road":
        road = goal.road
        edges = [start] if start == road else _path(net, start, road[0]) + [road]
        edges, goal_s = _extend(net, edges, goal.metres)
    else:
        dest = getattr(ego, "vlaad_destination", None)
        if not dest:
            raise ValueError(
                "route goal 'exit' needs the ego's planned exit (vlaad_destination); this "
                "scenario draws none (use an 'ahead' or 'road' goal)"
            )
        edges, goal_s = _extend(net, _path(net, start, str(dest)), goal.metres)
    lengths = tuple(float(_lanes(net, e)[0].length) for e in edges)
    if len(edges) == 1 and goal_s <= start_s:
        raise ValueError(f"route goal at s={goal_s:.1f} m is behind the start ({start_s:.1f} m)")
    return RoutePlan(tuple(edges), lengths, float(start_s), float(goal_s))


class RouteProgress:
    """The ego's progress along a `RoutePlan`, updated once per tick.

    Args:
        plan: the episode's plan.
        network: the episode's ``road.network``.
    """

    def __init__(self, plan: RoutePlan, network: Any) -> None:
        self.plan = plan
        self.net = network
        self.index = 0  # the planned road the ego was last seen on
        self.best_m = 0.0
        self.on_route = True
        self.off_route_ticks = 0

    @property
    def completed(self) -> bool:
        """The goal was reached."""
        return self.best_m >= self.plan.length_m - 1e-6

    @property
    def fraction(self) -> float:
        """Share of the plan driven, in [0, 1]."""
        return min(1.0, self.best_m / self.plan.length_m) if self.plan.length_m > 0 else 1.0

    def _locate(self, position: np.ndarray) -> tuple[int, float] | None:
        """(planned road index, road s) of ``position`` on the plan near ``self.index``."""
        best = None
        last = min(len(self.plan.edges), self.index + 3)
        for k in range(self.index, last):
            edge = self.plan.edges[k]
            for lane in _lanes(self.net, edge):
                s, lat = (float(v) for v in lane.local_coordinates(position))
                length = float(lane.length)
                if not -_END_TOLERANCE_M <= s <= length + _END_TOLERANCE_M:
                    continue
                half = float(lane.width_at(min(max(s, 0.0), length))) / 2.0
                if abs(lat) > half + LATERAL_TOLERANCE_M:
                    continue
                # A later road wins a tie: at a seam the ego has reached the next road.
                key = (abs(lat) > half, -k)
                if best is None or key < best[0]:
                    road_s = _road_s(self.net, edge, lane, min(max(s, 0.0), length))
                    best = (key, k, road_s)
        return None if best is None else (best[1], best[2])

    def update(self, position: Any) -> float:
        """Project the ego's ``position`` (x, y) onto the plan; returns the progress so far (m)."""
        found = self._locate(np.asarray(position, dtype=np.float64))
        self.on_route = found is not None
        if found is None:
            self.off_route_ticks += 1
            return self.best_m
        self.off_route_ticks = 0
        k, s = found
        self.index = k
        progress = self.plan.offset(k, s)
        if math.isfinite(progress):
            self.best_m = min(self.plan.length_m, max(self.best_m, progress))
        return self.best_m
