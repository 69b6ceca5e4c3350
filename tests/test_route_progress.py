"""`closedloop.progress`: route plans through the real road networks and progress along them."""

from __future__ import annotations

import numpy as np
import pytest

from vlaad_plugin.closedloop.progress import RouteGoal, RouteProgress, plan_route
from vlaad_plugin.sim.env import make_env


def reset(scenario: str, variant: int = 0, seed: int = 9_000_000):
    env = make_env(scenario, variant=variant, observation="none", frame_size=32)
    env.reset(seed=seed)
    return env


def drive_along(progress: RouteProgress, net, lanes, start_s: float = 0.0, step: float = 1.0):
    """Feed positions every ``step`` metres along ``lanes`` (lane indices) to ``progress``."""
    for k, index in enumerate(lanes):
        lane = net.get_lane(index)
        s = start_s if k == 0 else 0.0
        while s <= lane.length:
            progress.update(lane.position(s, 0.0))
            s += step
    return progress


def test_ahead_goal_on_a_motorway_counts_metres_along_the_road_and_lane_changes_are_free():
    env = reset("highway")
    u = env.unwrapped
    ego, net = u.vehicle, u.road.network
    plan = plan_route(env, RouteGoal("ahead", 250.0))
    assert plan.edges == (("0", "1"),) and plan.length_m == pytest.approx(250.0)
    progress = RouteProgress(plan, net)
    x0, y0 = ego.position
    for dx in np.arange(0.0, 101.0, 1.0):
        progress.update((x0 + dx, y0))
    assert progress.best_m == pytest.approx(100.0)
    other_lane_y = 4.0 if y0 != 4.0 else 0.0
    assert progress.update((x0 + 101.0, other_lane_y)) == pytest.approx(101.0)
    assert progress.update((x0 + 50.0, y0)) == pytest.approx(101.0)  # never decreases
    assert progress.update((x0 + 102.0, 40.0)) == pytest.approx(101.0)  # off the road
    assert not progress.on_route and progress.off_route_ticks == 1
    env.close()


def test_merge_route_runs_from_the_ramp_past_the_barrier():
    env = reset("merge", variant=0)
    u = env.unwrapped
    net = u.road.network
    plan = plan_route(env, RouteGoal("road", 40.0, ("c", "d")))
    assert plan.edges == (("j", "k"), ("k", "b"), ("b", "c"), ("c", "d"))
    goal = net.get_lane(("c", "d", 0)).position(plan.goal_s, 0.0)
    assert goal[0] == pytest.approx(350.0)  # 40 m past the barrier at x = 310
    progress = RouteProgress(plan, net)
    drive_along(progress, net, [("j", "k", 0), ("k", "b", 0)], start_s=plan.start_s)
    assert not progress.completed
    assert progress.best_m == pytest.approx(plan.length_m - 80.0 - 40.0, abs=1.5)
    drive_along(progress, net, [("b", "c", 1), ("c", "d", 1)])  # merged into the main road
    assert progress.completed and progress.fraction == 1.0
    env.close()


def test_intersection_counts_only_the_planned_exit():
    env = reset("intersection")
    u = env.unwrapped
    ego, net = u.vehicle, u.road.network
    dest = ego.vlaad_destination
    plan = plan_route(env, RouteGoal("exit", 25.0))
    assert plan.edges[0] == ("o0", "ir0") and plan.edges[-1][1] == dest
    assert plan.goal_s == pytest.approx(25.0)
    right = drive_along(RouteProgress(plan, net), net, _lanes(plan), plan.start_s)
    assert right.completed
    turn = plan.edges[1]
    wrong_exit = next(
        (turn[0], to) for to in sorted(net.graph[turn[0]]) if to != turn[1]
    )  # another turn out of the same junction entry
    wrong_road = (wrong_exit[1], next(iter(net.graph[wrong_exit[1]])))
    wrong = drive_along(
        RouteProgress(plan, net),
        net,
        [(*plan.edges[0], 0), (*wrong_exit, 0), (*wrong_road, 0)],
        plan.start_s,
    )
    assert not wrong.completed
    at_junction = plan.lengths[0] - plan.start_s
    # Progress stops a few metres into the junction, where the two turns still overlap.
    assert at_junction - 1.0 <= wrong.best_m < at_junction + 12.0
    assert wrong.off_route_ticks > 20
    env.close()


def test_roundabout_plan_leaves_by_the_planned_exit_and_goes_past_its_crossing():
    env = reset("roundabout", variant=1)
    u = env.unwrapped
    net = u.road.network
    dest = u.vehicle.vlaad_destination
    plan = plan_route(env, RouteGoal("exit", 40.0))
    exit_index = [e[1] for e in plan.edges].index(dest)
    assert plan.edges[exit_index + 1][0] == dest  # onto the road beyond the exit lane
    assert plan.lengths[exit_index] + plan.goal_s == pytest.approx(40.0)
    progress = drive_along(RouteProgress(plan, net), net, _lanes(plan), plan.start_s, 0.5)
    assert progress.completed
    env.close()


def _lanes(plan):
    return [(*edge, 0) for edge in plan.edges]


def test_route_goal_is_validated():
    with pytest.raises(ValueError, match="kind"):
        RouteGoal("somewhere", 10.0)
    with pytest.raises(ValueError, match="exactly when kind is 'road'"):
        RouteGoal("road", 10.0)
    with pytest.raises(ValueError, match="metres"):
        RouteGoal("ahead", 0.0)
    goal = RouteGoal("road", 40, ("c", "d"))
    assert RouteGoal.from_dict(goal.to_dict()) == goal
    env = reset("highway")
    with pytest.raises(ValueError, match="planned exit"):
        plan_route(env, RouteGoal("exit", 25.0))
    env.close()
