"""Actors and roads added to highway-env: pedestrians, contact logging, per-scenario IDM classes.

highway-env has no pedestrians and does not remember who hit whom (`handle_collisions` only sets
``crashed`` on both parties). `InstrumentedRoad` re-implements `Road.step` with the same physics
and order, and additionally steps the `Pedestrian` objects and records every contact that newly
crashes a party in ``road.contacts`` as ``(sim_step, a, b)`` (``b`` is None when the partner of a
crash could not be attributed).

Two of its searches skip work and keep highway-env's answers (``tests/test_road_drawing.py``):
collisions are checked only for pairs that highway-env's own first test does not rule out
(`collision_candidates`), and `neighbour_vehicles` looks only at actors near the searched lanes
(`neighbour_candidates`).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import RoadObject

from vlaad_plugin.sim.lane_search import IndexedRoadNetwork, lane_table

__all__ = [
    "Pedestrian",
    "InstrumentedRoad",
    "InstrumentedRegulatedRoad",
    "UrbanIDMVehicle",
    "instrument_road",
    "collision_candidates",
    "collision_pairs",
    "neighbour_candidates",
    "actor_id",
    "actor_class",
    "others",
    "distance",
    "ContinuousMergeGenericEnv",
    "ContinuousRoundaboutGenericEnv",
]


class Pedestrian(RoadObject):
    """A pedestrian walking back and forth across the road at a crossing.

    It walks from ``start`` along ``direction`` for ``span`` metres at ``walk_speed``, waits
    ``wait_s`` seconds, and walks back. It is solid (a hit crashes the vehicle and the pedestrian,
    who then stops) and sits in ``road.objects``, so IDM drivers brake for it when it is in their
    lane, and the ego's observation sees it like an obstacle.
    """

    LENGTH: float = 1.0
    WIDTH: float = 1.0

    def __init__(
        self,
        road: Road,
        start,
        direction,
        span: float,
        walk_speed: float = 1.4,
        wait_s: float = 2.0,
        phase_s: float = 0.0,
    ) -> None:
        start = np.asarray(start, dtype=np.float64)
        direction = np.asarray(direction, dtype=np.float64)
        direction = direction / (np.linalg.norm(direction) + 1e-12)
        super().__init__(road, start, float(np.arctan2(direction[1], direction[0])), 0.0)
        self.start = start
        self.axis = direction
        self.span = float(span)
        self.walk_speed = float(walk_speed)
        self.wait_s = float(wait_s)
        self.progress = 0.0  # metres walked along the current crossing
        self.sign = 1.0  # +1 walking out, -1 walking back
        self.wait_left = float(phase_s)
        self.check_collisions = False  # vehicles check against it (objects never move in Road.step)

    def step(self, dt: float) -> None:
        """Advance the walk by ``dt`` seconds (a crashed pedestrian stays where it fell)."""
        if self.crashed:
            self.speed = 0.0
            return
        if self.wait_left > 0:
            self.wait_left = max(0.0, self.wait_left - dt)
            self.speed = 0.0
            return
        self.speed = self.walk_speed
        self.progress += self.walk_speed * dt
        if self.progress >= self.span:
            self.progress = 0.0
            self.start = self.start + self.sign * self.axis * self.span
            self.sign = -self.sign
            self.wait_left = self.wait_s
            self.speed = 0.0
        self.heading = float(np.arctan2(self.sign * self.axis[1], self.sign * self.axis[0]))
        self.position = self.start + self.sign * self.axis * self.progress


class UrbanIDMVehicle(IDMVehicle):
    """IDM traffic for intersection scenes.

    `IntersectionEnv` overwrites ``DISTANCE_WANTED`` and the comfort accelerations on the class it
    is given, for the whole process; giving it this subclass keeps `IDMVehicle` itself (used by the
    expert's shadow driver and by other scenarios in the same process) untouched.
    """


def _collide(road: Road, a: RoadObject, b: RoadObject, dt: float) -> None:
    before = (a.crashed, b.crashed, getattr(a, "impact", None), getattr(b, "impact", None))
    a.handle_collisions(b, dt)
    if (a.crashed and not before[0]) or (b.crashed and not before[1]):
        road.contacts.append((road.sim_steps, a, b))
    # A predicted overlap within dt sets `impact`; the vehicle's next step then pushes it and
    # sets `crashed`. Remember the partner so that crash is attributed too.
    if getattr(a, "impact", None) is not before[2] and getattr(a, "impact", None) is not None:
        a.vlaad_impact_partner = b
    if getattr(b, "impact", None) is not before[3] and getattr(b, "impact", None) is not None:
        b.vlaad_impact_partner = a


def _instrumented_step(road: Road, dt: float) -> None:
    # Same order as highway_env.road.road.Road.step, plus pedestrians and the contact log.
    if not hasattr(road, "contacts"):
        road.contacts = []
        road.sim_steps = 0
    road.sim_steps += 1
    for obj in road.objects:
        if isinstance(obj, Pedestrian):
            obj.step(dt)
    for vehicle in road.vehicles:
        was = vehicle.crashed
        vehicle.step(dt)
        if vehicle.crashed and not was:
            partner = getattr(vehicle, "vlaad_impact_partner", None)
            road.contacts.append((road.sim_steps, vehicle, partner))
    for vehicle, other in collision_candidates(road, dt):
        _collide(road, vehicle, other, dt)


def collision_pairs(road: Road) -> list[tuple[RoadObject, RoadObject]]:
    """Every (vehicle, other) pair `Road.step` checks, in its order: each vehicle against the
    vehicles after it, then against every object."""
    actors = list(road.vehicles) + list(road.objects)
    return [(v, o) for i, v in enumerate(road.vehicles) for o in actors[i + 1 :]]


def collision_candidates(road: Road, dt: float):
    """`collision_pairs`, in order, minus pairs highway-env's own first test rules out.

    `RoadObject._is_colliding` returns "no contact, none predicted" at once when two centres lie
    farther apart than ``(diagonal_a + diagonal_b) / 2 + speed_a * dt``; such a pair changes
    nothing, so it is skipped here (with a 1e-6 m slack against rounding, and never on NaN). Any
    actor class with its own collision methods makes every pair a candidate.
    """
    vehicles, actors = road.vehicles, list(road.vehicles) + list(road.objects)
    n = len(vehicles)
    if n == 0:
        return []
    stock = all(
        type(a).handle_collisions is RoadObject.handle_collisions
        and type(a)._is_colliding is RoadObject._is_colliding
        for a in actors
    )
    if not stock:
        return collision_pairs(road)
    pos = np.array([a.position for a in actors], dtype=np.float64)  # (N, 2)
    diag = np.array([a.diagonal for a in actors], dtype=np.float64)  # (N,)
    speed = np.array([v.speed for v in vehicles], dtype=np.float64)  # (n,)
    gap = np.hypot(*(pos[None, :, :] - pos[:n, None, :]).transpose(2, 0, 1))  # (n, N)
    reach = (diag[:n, None] + diag[None, :]) / 2 + speed[:, None] * dt + 1e-6  # (n, N)
    near = ~(gap > reach)  # NaN stays a candidate
    return [
        (vehicles[i], actors[j]) for i in range(n) for j in np.flatnonzero(near[i, i + 1 :]) + i + 1
    ]


def neighbour_candidates(road: Road, lane_index) -> tuple[list, list] | None:
    """The vehicles and objects (each in road order) that `Road.neighbour_vehicles` could find
    on ``lane_index`` or, with ``neighbour_vehicles_connected_lanes``, on a lane leading into or
    out of it; None when the stock search is as fast (`LaneTable.large`) or no bound applies (an
    unindexed network, a lane not in the table).

    An actor counts there only if ``lane.on_lane(position, margin=1)`` holds for a searched
    lane; `LaneTable.maybe_on_lane` rules the others out.
    """
    net = road.network
    if not isinstance(net, IndexedRoadNetwork):
        return None
    table = lane_table(net)
    if not table.large:
        return None
    _from, _to, _ = lane_index
    searched = [tuple(lane_index)]
    if road.neighbour_vehicles_connected_lanes:
        searched += [(_to, b, i) for b, group in net.graph.get(_to, {}).items()
                     for i in range(len(group))]  # fmt: skip
        searched += [(a, _from, i) for a, ends in net.graph.items()
                     for i in range(len(ends.get(_from, ())))]  # fmt: skip
    columns = [table.column.get(index) for index in searched]
    if None in columns:
        return None
    vehicles, objects = road.vehicles, road.objects
    actors = list(vehicles) + list(objects)
    if not actors:
        return [], []
    pos = np.array([a.position for a in actors], dtype=np.float64)  # (N, 2)
    near = table.maybe_on_lane(pos, columns).any(axis=1)  # (N,)
    n = len(vehicles)
    return (
        [v for v, keep in zip(vehicles, near[:n], strict=True) if keep],
        [o for o, keep in zip(objects, near[n:], strict=True) if keep],
    )


def _neighbours(road: Road, stock, vehicle, lane_index):
    """``stock(vehicle, lane_index)`` (highway-env's search) over `neighbour_candidates` only."""
    lane_index = lane_index or vehicle.lane_index
    kept = neighbour_candidates(road, lane_index) if lane_index else None
    if kept is None:
        return stock(vehicle, lane_index)
    everyone = road.vehicles, road.objects
    road.vehicles, road.objects = kept
    try:
        return stock(vehicle, lane_index)
    finally:
        road.vehicles, road.objects = everyone


class InstrumentedRoad(Road):
    """`Road` that steps pedestrians, logs contacts in ``self.contacts`` and searches neighbours
    among the actors near the lane only (`neighbour_candidates`: same answers)."""

    def step(self, dt: float) -> None:
        _instrumented_step(self, dt)

    def neighbour_vehicles(self, vehicle, lane_index=None):
        return _neighbours(self, super().neighbour_vehicles, vehicle, lane_index)


class InstrumentedRegulatedRoad(RegulatedRoad):
    """`RegulatedRoad` (intersection priority rules) with pedestrians, the contact log and the
    same neighbour search as `InstrumentedRoad`."""

    def step(self, dt: float) -> None:
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        _instrumented_step(self, dt)

    def neighbour_vehicles(self, vehicle, lane_index=None):
        return _neighbours(self, super().neighbour_vehicles, vehicle, lane_index)


def instrument_road(road: Road) -> Road:
    """Switch a freshly built road to its instrumented class in place (same state, new step)."""
    if isinstance(road, InstrumentedRoad | InstrumentedRegulatedRoad):
        return road
    if type(road) is RegulatedRoad:
        road.__class__ = InstrumentedRegulatedRoad
    elif type(road) is Road:
        road.__class__ = InstrumentedRoad
    else:
        raise TypeError(
            f"expected a highway-env Road or RegulatedRoad, got {type(road).__name__}: "
            "a scenario with its own Road subclass needs its own instrumented class"
        )
    road.contacts = []
    road.sim_steps = 0
    return road


def actor_id(road: Road, obj: RoadObject) -> int:
    """A stable integer id for a road actor (assigned in order of first sight; survives deepcopy)."""
    vid = getattr(obj, "vlaad_id", None)
    if vid is None:
        vid = getattr(road, "vlaad_next_id", 0)
        road.vlaad_next_id = vid + 1
        obj.vlaad_id = vid
    return vid


def actor_class(obj: RoadObject) -> str:
    """A CARLA-like type string: ``vehicle.<class>``, ``walker.pedestrian``, ``static.obstacle``."""
    from highway_env.vehicle.kinematics import Vehicle

    if isinstance(obj, Pedestrian):
        return "walker.pedestrian"
    if isinstance(obj, Vehicle):
        return f"vehicle.{type(obj).__name__}"
    return f"static.{type(obj).__name__.lower()}"


def _continuous_safe(base):
    """A subclass of a highway-env env whose reward terms accept continuous actions.

    merge and roundabout compute ``action in [0, 2]`` (a discrete lane-change test), which raises
    for a numpy action; the lane-change term is meaningless for continuous control, so pass None.
    """

    class _Env(base):
        def _rewards(self, action):
            return super()._rewards(None)

    _Env.__name__ = _Env.__qualname__ = f"Continuous{base.__name__}"
    _Env.__module__ = __name__
    return _Env


def _make_continuous_envs():
    from highway_env.envs.merge_env import MergeGenericEnv
    from highway_env.envs.roundabout_env import RoundaboutGenericEnv

    return _continuous_safe(MergeGenericEnv), _continuous_safe(RoundaboutGenericEnv)


ContinuousMergeGenericEnv, ContinuousRoundaboutGenericEnv = _make_continuous_envs()


def others(road: Road, ego: object) -> list:
    """Every actor on ``road`` but ``ego``: its vehicles, then its objects (obstacles,
    pedestrians), in the road's order."""
    return [a for a in list(road.vehicles) + list(road.objects) if a is not ego]


def distance(a: object, b: object) -> float:
    """Metres between two actors' centres."""
    return float(np.hypot(*(np.asarray(a.position) - np.asarray(b.position))))
