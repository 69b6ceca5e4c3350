"""Route completion through the real `run_episode`: measured along the planned route, complete
only at the route's goal (the planned exit), and honest about an ego that leaves the route."""

from __future__ import annotations

import numpy as np
import pytest

from vlaad_plugin.closedloop.rollout import ExpertAgentFactory, RolloutConfig, run_episode
from vlaad_plugin.closedloop.routes import (
    NOMINAL_LENGTH_M,
    ROUTE_GOALS,
    Route,
    make_routes,
    route_duration_s,
)
from vlaad_plugin.policies.expert import PrivilegedExpert

CONFIG = RolloutConfig(frame_size=32, record_risk=False)


def test_every_scenario_has_a_goal_and_a_budget_from_its_geometry():
    assert set(ROUTE_GOALS) == set(NOMINAL_LENGTH_M)
    budgets = {s: route_duration_s(s) for s in ROUTE_GOALS}
    assert budgets == {
        "highway": 18.0,
        "highway-blocked": 26.0,
        "merge": 25.0,
        "roundabout": 29.0,
        "intersection": 20.0,
    }
    [route] = make_routes(["merge/v0"], 1)
    assert route.duration_s == 25.0 and route.goal == ROUTE_GOALS["merge"]
    assert Route.from_dict(route.to_dict()) == route


def test_the_expert_completes_a_merge_route_past_the_ramp_barrier():
    rec = run_episode(ExpertAgentFactory().build(), Route("merge", 0, 9_000_000, 25.0), 0, CONFIG)
    assert rec["outcome"] == "completed"
    assert rec["route_completion"] == 100.0 and rec["driving_score"] == 100.0
    assert rec["route_plan"]["edges"][0] == ["j", "k"]  # started on the ramp
    assert rec["route_plan"]["edges"][-1] == ["c", "d"]  # ended past the barrier at x = 310
    assert rec["progress_m"] == pytest.approx(rec["route_length_m"])
    assert 250.0 < rec["route_length_m"] <= NOMINAL_LENGTH_M["merge"]


class OnEmptyRoad:
    """Sends one action on a motorway emptied of traffic on its first tick."""

    def __init__(self, acceleration: float) -> None:
        self.action = np.array([acceleration, 0.0], np.float32)

    def reset(self) -> None:
        self.cleared = False

    def act(self, env, frame):
        u = env.unwrapped
        if not self.cleared:
            u.road.vehicles[:] = [u.vehicle]
            self.cleared = True
        return self.action


def test_route_completion_is_progress_along_the_road_not_distance_driven():
    route = Route("highway", 0, 9_000_001, 8.0)
    cruise = run_episode(OnEmptyRoad(0.0), route, 0, CONFIG)
    # Full braking from 25 m/s stops after 62.5 m in 5 s, then the ego rolls backwards.
    back = run_episode(OnEmptyRoad(-1.0), route, 0, CONFIG)
    for rec in (cruise, back):
        assert rec["outcome"] == "timeout" and not rec["infractions"]
        assert rec["route_length_m"] == pytest.approx(250.0)
        assert rec["route_completion"] == pytest.approx(100.0 * rec["progress_m"] / 250.0)
    assert cruise["progress_m"] == pytest.approx(1000.0 * cruise["km"], rel=1e-3)
    assert back["progress_m"] == pytest.approx(62.5, abs=1.5)  # the farthest point reached
    assert 1000.0 * back["km"] > back["progress_m"] + 15.0  # driving back is not progress


class WrongExitExpert:
    """The privileged expert, told (after the route was planned) to take another exit."""

    def __init__(self) -> None:
        self.expert = PrivilegedExpert()

    def reset(self) -> None:
        self.expert.reset()
        self.switched = False

    def act(self, env, frame):
        ego = env.unwrapped.vehicle
        if not self.switched:
            exits = env.spec_info.ego_destinations
            ego.vlaad_destination = exits[(exits.index(ego.vlaad_destination) + 1) % len(exits)]
            self.switched = True
        return self.expert.act(env)


@pytest.mark.parametrize("seed", [9_000_100])
def test_another_exit_than_the_planned_one_is_off_route_and_not_complete(seed):
    route = Route("intersection", 0, seed, 30.0)
    right = run_episode(ExpertAgentFactory().build(), route, 0, CONFIG)
    assert right["outcome"] == "completed" and right["route_completion"] == 100.0
    wrong = run_episode(WrongExitExpert(), route, 0, CONFIG)
    assert wrong["outcome"] == "off_route"
    assert not wrong["infractions"]  # leaving the route is charged in RC, as CARLA does
    assert 0.0 < wrong["route_completion"] < 80.0
    assert wrong["driving_score"] == pytest.approx(wrong["route_completion"])
