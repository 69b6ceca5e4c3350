"""Actors and roads added to highway-env: pedestrians, contact logging, per-scenario IDM classes.

highway-env has no pedestrians and does not remember who hit whom (`handle_collisions` only sets
``crashed`` on both parties). `InstrumentedRoad` re-implements `Road.step` with the same physics
and order, and additionally steps the `Pedestrian` objects and records every contact that newly
crashes a party in ``road.contacts`` as ``(sim_step, a, b)`` (``b`` is None when the partner of a
crash could not be attributed).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import RoadObject

__all__ = [
    "Pedestrian",
    "InstrumentedRoad",
    "InstrumentedRegulatedRoad",
    "UrbanIDMVehicle",
    "instrument_road",
    "actor_id",
    "actor_class",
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
    for i, vehicle in enumerate(road.vehicles):
        for other in road.vehicles[i + 1 :]:
            _collide(road, vehicle, other, dt)
        for other in road.objects:
            _collide(road, vehicle, other, dt)


class InstrumentedRoad(Road):
    """`Road` that steps pedestrians and logs contacts in ``self.contacts``."""

    def step(self, dt: float) -> None:
        _instrumented_step(self, dt)


class InstrumentedRegulatedRoad(RegulatedRoad):
    """`RegulatedRoad` (intersection priority rules) with pedestrians and the contact log."""

    def step(self, dt: float) -> None:
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        _instrumented_step(self, dt)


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
