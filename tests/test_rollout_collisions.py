"""Collisions end to end: scripted agents crash through the real `run_episode` and the real sim.

Each scripted agent sets its scene up on its first tick (other traffic removed, one actor placed)
and then drives into it, so the outcome does not hang on traffic. The expected infraction
penalty is computed here from the paper's formula, IS = 1 / (1 + sum_j c_j n_j) with
c = 1.0 pedestrian, 0.70 vehicle, 0.60 layout (CARLA leaderboard 2.1), and DS = RC x IS.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlaad_plugin.closedloop.progress import RouteGoal
from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
from vlaad_plugin.closedloop.routes import Route
from vlaad_plugin.sim.actors import Pedestrian
from vlaad_plugin.sim.env import CollideEnv

PAPER_COEFFICIENT = {"pedestrian": 1.0, "vehicle": 0.70, "layout": 0.60, "offroad": 0.60}
CONFIG = RolloutConfig(frame_size=32, record_risk=False)
LONG = RouteGoal("ahead", 1000.0)  # a motorway route no scripted agent completes


def steer_towards(ego, point) -> float:
    """Steering in [-1, 1] (45 deg full scale) that points the ego at ``point``."""
    d = np.asarray(point, dtype=np.float64) - ego.position
    angle = (math.atan2(d[1], d[0]) - ego.heading + math.pi) % (2 * math.pi) - math.pi
    return float(np.clip(angle / (math.pi / 4), -1.0, 1.0))


class ScriptedAgent:
    """Sets the scene on the first tick (`setup`), then steers at `target` with `throttle`."""

    throttle = 1.0

    def reset(self) -> None:
        self.tick = 0

    def act(self, env, frame):
        u = env.unwrapped
        if self.tick == 0:
            u.road.vehicles[:] = [u.vehicle] + self.setup(u)
        self.tick += 1
        return np.array([self.throttle, steer_towards(u.vehicle, self.target(u))], np.float32)


class IntoStalledVehicle(ScriptedAgent):
    """Stops the nearest car ahead in the ego's lane (a breakdown) and drives into it."""

    def setup(self, u):
        ego = u.vehicle
        ahead = [
            v
            for v in u.road.vehicles
            if v is not ego and v.lane_index == ego.lane_index and v.position[0] > ego.position[0]
        ]
        self.stalled = min(ahead, key=lambda v: v.position[0])
        self.stalled.speed = 0.0
        self.stalled.target_speed = 0.0
        return [self.stalled]

    def target(self, u):
        return self.stalled.position


class IntoObstacle(ScriptedAgent):
    """Drives into the stalled object blocking the ego's lane (highway-blocked)."""

    def setup(self, u):
        return []

    def target(self, u):
        ego = u.vehicle
        return min(
            (o for o in u.road.objects if o.position[0] > ego.position[0]),
            key=lambda o: o.position[0],
        ).position


class IntoPedestrian(ScriptedAgent):
    """Moves a pedestrian 12 m in front of the ego, standing still, and drives into them."""

    throttle = 0.5

    def setup(self, u):
        ego = u.vehicle
        self.walker = next(o for o in u.road.objects if isinstance(o, Pedestrian))
        ahead = ego.position + 12.0 * np.array([math.cos(ego.heading), math.sin(ego.heading)])
        self.walker.start, self.walker.position = ahead.copy(), ahead.copy()
        self.walker.wait_left = 1e9
        return []

    def target(self, u):
        return self.walker.position


def off_the_road(env, frame):
    return np.array([0.5, 1.0], np.float32)  # full left lock


def expected_penalty(infractions) -> float:
    return 1.0 / (1.0 + sum(PAPER_COEFFICIENT[i["type"]] for i in infractions))


@pytest.mark.parametrize(
    ("agent", "scenario", "kind", "other_class"),
    [
        (IntoStalledVehicle(), "highway", "vehicle", "vehicle.IDMVehicle"),
        (IntoObstacle(), "highway-blocked", "layout", "static.obstacle"),
        (IntoPedestrian(), "intersection", "pedestrian", "walker.pedestrian"),
        (off_the_road, "highway", "offroad", "static.roadside"),
    ],
)
def test_a_scripted_crash_is_one_infraction_with_the_papers_penalty(
    agent, scenario, kind, other_class
):
    goal = LONG if scenario.startswith("highway") else None  # intersection: its planned exit
    route = Route(scenario, 0, 1, duration_s=20.0, goal=goal)
    rec = run_episode(agent, route, 0, CONFIG)
    assert rec["outcome"] == "collision"
    assert [(i["type"], i["other_class"]) for i in rec["infractions"]] == [(kind, other_class)]
    assert not rec["infractions"][0].get("inferred", False)
    assert rec["infraction_penalty"] == pytest.approx(expected_penalty(rec["infractions"]))
    # RC is the progress along the planned route over the plan's length: never more than the
    # distance driven (less when the ego swerves off the road).
    assert rec["route_completion"] == pytest.approx(
        100.0 * rec["progress_m"] / rec["route_length_m"]
    )
    assert 0.0 < rec["progress_m"] <= 1000.0 * rec["km"] + 1e-6
    assert 0.0 < rec["route_completion"] < 100.0
    assert rec["driving_score"] == pytest.approx(
        rec["route_completion"] * rec["infraction_penalty"]
    )
    assert rec["ticks"] < 20.0 * CONFIG.control_hz  # the crash ended it, not the budget


class CrashWithoutContact:
    """Marks the ego crashed on its 4th tick with nothing touching it (highway-env's `impact`)."""

    def reset(self) -> None:
        self.tick = 0

    def act(self, env, frame):
        self.tick += 1
        if self.tick == 4:
            env.unwrapped.vehicle.crashed = True
        return np.array([0.0, 0.0], np.float32)


def test_a_crash_the_sim_did_not_log_is_inferred_from_the_nearest_actor():
    rec = run_episode(CrashWithoutContact(), Route("highway", 0, 1, 5.0, LONG), 0, CONFIG)
    assert rec["outcome"] == "collision"
    assert rec["ticks"] == 4
    [inf] = rec["infractions"]
    assert inf["inferred"] is True and inf["type"] == "vehicle"
    assert "contact not logged" in inf["message"]
    assert rec["infraction_penalty"] == pytest.approx(1.0 / 1.7)


def test_standing_still_ends_the_route_as_stuck_after_the_configured_time():
    config = RolloutConfig(frame_size=32, record_risk=False, stuck_seconds=1.0)
    rec = run_episode(
        lambda env, frame: np.array([-1.0, 0.0], np.float32),
        Route("highway", 0, 1, 20.0, LONG),
        0,
        config,
    )
    assert rec["outcome"] == "stuck"
    [inf] = rec["infractions"]
    assert inf["type"] == "stuck"
    # Full braking from 25 m/s at 5 m/s^2 takes 5 s (100 ticks); then 1 s (20 ticks) standing.
    assert 100 <= rec["ticks"] <= 125
    assert rec["infraction_penalty"] == 1.0  # blocked ends the route, with no penalty of its own
    assert rec["driving_score"] == pytest.approx(rec["route_completion"])


def test_a_contact_reported_twice_in_one_tick_counts_once(monkeypatch):
    step = CollideEnv.step
    doubled = []

    def step_reporting_twice(self, action):
        out = step(self, action)
        out[4]["infractions"] = [dict(i) for i in out[4]["infractions"] for _ in range(2)]
        doubled.extend(out[4]["infractions"])
        return out

    monkeypatch.setattr(CollideEnv, "step", step_reporting_twice)
    rec = run_episode(IntoObstacle(), Route("highway-blocked", 0, 1, 20.0, LONG), 0, CONFIG)
    assert rec["outcome"] == "collision"
    assert len(doubled) == 2  # the sim did report the contact twice
    assert [i["type"] for i in rec["infractions"]] == ["layout"]
    assert rec["infraction_penalty"] == pytest.approx(1.0 / 1.6)
