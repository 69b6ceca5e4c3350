"""The fast simulator paths equal highway-env's own, exactly: frames, closest lanes, collisions.

`vlaad_plugin.sim.road_drawing` (frames drawn without off-frame lines), `vlaad_plugin.sim.
lane_search` (the closest lane without measuring every lane) and the collision candidates of
`vlaad_plugin.sim.actors` (pairs highway-env's first test rules out are skipped) are compared
with the stock code over random scenes, ticks, cameras and positions.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import RoadObject
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vlaad_plugin.sim import SCENARIOS, make_env, road_drawing, stock_camera
from vlaad_plugin.sim import actors as sim_actors
from vlaad_plugin.sim.lane_search import IndexedRoadNetwork, index_network

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
NAMES = sorted(SCENARIOS)
SCENE = {  # a scene: any scenario and variant, driven for some ticks from a seed
    "scenario": st.sampled_from(NAMES),
    "variant": st.integers(0, 3),
    "seed": st.integers(0, 10_000),
    "ticks": st.integers(0, 60),
}
SLOW = settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)  # fmt: skip


def _driven(scenario: str, variant: int, seed: int, ticks: int, steer: float, frame_size=64):
    env = make_env(scenario, variant=variant, frame_size=frame_size, observation="none")
    env.reset(seed=seed)
    action = np.array([0.4, steer], np.float32)
    for _ in range(ticks):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return env


def _both(viewer, vehicle):
    viewer.observer_vehicle = vehicle
    viewer.display()
    stock = viewer.get_image().copy()
    road_drawing.display(viewer)
    return stock, viewer.get_image()


@SLOW
@given(
    **SCENE,
    steer=st.floats(-0.3, 0.3),
    frame_size=st.sampled_from([32, 64, 128]),
    other=st.booleans(),
)
def test_frames_equal_highway_env_pixel_for_pixel(
    scenario, variant, seed, ticks, steer, frame_size, other
):
    env = _driven(scenario, variant, seed, ticks, steer, frame_size)
    u = env.unwrapped
    vehicles = u.road.vehicles
    vehicle = vehicles[-1] if other and len(vehicles) > 1 else u.vehicle
    stock, fast = _both(EnvViewer(u), vehicle)
    assert stock.shape == (frame_size, frame_size, 3)
    np.testing.assert_array_equal(fast, stock)


@SLOW
@given(
    scenario=st.sampled_from(["highway", "merge", "roundabout", "intersection"]),
    seed=st.integers(0, 10_000),
    ticks=st.integers(0, 40),
    draw=st.integers(0, 2**31 - 1),
)
def test_stock_cameras_equal_highway_env_with_zoom_and_shift(scenario, seed, ticks, draw):
    env = _driven(scenario, 0, seed, ticks, 0.0)
    u = env.unwrapped
    camera = stock_camera(
        scenario,
        scaling_range=(0.4, 2.5),
        centering_jitter=0.4,
        rng=np.random.default_rng(draw),
    )
    stock, fast = _both(EnvViewer(u, config=camera.viewer_config(u.config)), u.vehicle)
    np.testing.assert_array_equal(fast, stock)


def test_other_viewers_are_drawn_by_highway_env_itself(monkeypatch):
    env = _driven("roundabout", 0, 1, 5, 0.0)
    viewer = EnvViewer(env.unwrapped)
    called = []
    monkeypatch.setattr(viewer, "display", lambda: called.append(True))
    monkeypatch.setattr(viewer, "SAVE_IMAGES", True)
    road_drawing.display(viewer)
    assert called == [True]


def test_a_lane_of_another_class_is_drawn_in_full(monkeypatch):
    class BentLane(StraightLane):  # a user's lane class: no geometric bound is assumed for it
        pass

    env = _driven("highway", 0, 3, 0, 0.0)
    u = env.unwrapped
    u.road.network.graph["0"]["1"][0].__class__ = BentLane
    viewer = EnvViewer(u)
    viewer.observer_vehicle = u.vehicle
    viewer.display()
    stock = viewer.get_image().copy()
    drawn = []
    real = road_drawing.LaneGraphics.display
    monkeypatch.setattr(
        road_drawing.LaneGraphics, "display", lambda lane, s: drawn.append(lane) or real(lane, s)
    )
    road_drawing.display(viewer)
    np.testing.assert_array_equal(viewer.get_image(), stock)
    assert [type(lane) for lane in drawn] == [BentLane]


# ---- closest lane -------------------------------------------------------------------------------
def _network(scenario: str, variant: int, seed: int):
    env = make_env(scenario, variant=variant, frame_size=32, observation="none")
    env.reset(seed=seed)
    return env.unwrapped.road.network


@SLOW
@given(
    scenario=st.sampled_from(NAMES),
    variant=st.integers(0, 3),
    seed=st.integers(0, 1000),
    draw=st.integers(0, 2**31 - 1),
)
def test_closest_lane_equals_the_stock_search(scenario, variant, seed, draw):
    net = _network(scenario, variant, seed)
    assert type(net) is IndexedRoadNetwork
    rng = np.random.default_rng(draw)
    points = []
    for lane in net.lanes_list():  # on and beside every lane, past both ends
        for s in rng.uniform(-15, lane.length + 15, 4):
            points.append(lane.position(s, rng.uniform(-9, 9)))
    points += list(rng.uniform(-400, 700, (40, 2)))
    for p in points:
        for heading in (None, float(rng.uniform(-7, 7))):
            want = RoadNetwork.get_closest_lane_index(net, p, heading)
            assert net.get_closest_lane_index(p, heading) == want


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # highway-env's own NaN arithmetic
def test_closest_lane_ties_go_to_the_first_lane_and_bad_input_to_the_stock_code():
    net = _network("roundabout", 0, 0)
    lane = net.lanes_list()[5]
    twin = (lane, lane)  # the same geometry twice: equal distances, the first index must win
    net.add_lane("tie-a", "tie-b", twin[0])
    net.add_lane("tie-c", "tie-d", twin[1])
    p = lane.position(lane.length / 2, 0.0)
    assert net.get_closest_lane_index(p) == RoadNetwork.get_closest_lane_index(net, p)
    for q, h in ((np.array([np.nan, 0.0]), None), (p, math.nan), (p, math.inf)):
        assert net.get_closest_lane_index(q, h) == RoadNetwork.get_closest_lane_index(net, q, h)


def test_a_network_gaining_lanes_is_searched_again():
    net = _network("intersection", 0, 0)
    p = np.array([500.0, 500.0])
    before = net.get_closest_lane_index(p)
    net.add_lane("far-a", "far-b", StraightLane([495.0, 500.0], [505.0, 500.0]))
    assert before != ("far-a", "far-b", 0)
    assert net.get_closest_lane_index(p) == ("far-a", "far-b", 0)
    assert index_network(net) is net


# ---- collisions ---------------------------------------------------------------------------------
@SLOW
@given(
    **SCENE,
    dt=st.sampled_from([0.05, 0.5, 3.0]),
    offset=st.tuples(st.floats(-9, 9), st.floats(-9, 9)),
    speed=st.floats(-5, 30),
)
def test_skipped_pairs_are_those_highway_env_rules_out(
    scenario, variant, seed, ticks, dt, offset, speed
):
    road = _driven(scenario, variant, seed, ticks, 0.1).unwrapped.road
    # Put one actor near the first vehicle, at about highway-env's pre-check distance.
    near = (list(road.vehicles[1:]) + list(road.objects))[0]
    near.position = road.vehicles[0].position + np.array(offset)
    road.vehicles[0].speed = speed
    every = sim_actors.collision_pairs(road)
    kept = sim_actors.collision_candidates(road, dt)
    assert [pair for pair in every if pair in kept] == kept  # a subsequence, in stock order
    for a, b in every:
        if (a, b) not in kept:
            intersecting, will_intersect, _ = a._is_colliding(b, dt)
            assert not intersecting and not will_intersect


def test_actors_with_their_own_collision_rule_make_every_pair_a_candidate():
    road = _driven("highway-blocked", 0, 2, 0, 0.0).unwrapped.road

    class Odd(RoadObject):
        def _is_colliding(self, other, dt):
            return True, True, np.zeros(2)

    road.objects[0].__class__ = Odd
    every = sim_actors.collision_pairs(road)
    assert sim_actors.collision_candidates(road, 0.05) == every


# ---- neighbours ---------------------------------------------------------------------------------
@SLOW
@given(
    **SCENE,
    offset=st.tuples(st.floats(-12, 12), st.floats(-12, 12)),
)
def test_neighbours_equal_the_stock_search(scenario, variant, seed, ticks, offset):
    road = _driven(scenario, variant, seed, ticks, 0.1).unwrapped.road
    others = list(road.vehicles[1:]) + list(road.objects)
    others[0].position = road.vehicles[0].position + np.array(offset)  # one actor close by
    road.network.get_closest_lane_index(road.vehicles[0].position)  # the lane table is built
    indexes = _lane_indexes(road.network)
    lanes = [None] + indexes[:: max(1, len(indexes) // 8)]  # the vehicle's own, and others
    for scene in (road, copy.deepcopy(road)):  # a copy (an expert's plan, a lookahead) as well
        for vehicle in scene.vehicles:
            for lane_index in lanes:
                want = Road.neighbour_vehicles(scene, vehicle, lane_index)  # highway-env's own
                assert scene.neighbour_vehicles(vehicle, lane_index) == want
    assert len(road.vehicles) + len(road.objects) == len(others) + 1  # the lists are whole again


def _lane_indexes(net):
    return [(a, b, i) for a, ends in net.graph.items() for b, group in ends.items()
            for i in range(len(group))]  # fmt: skip


def test_large_networks_take_the_bounded_search_and_small_ones_the_stock_one():
    for scenario, large in (("roundabout", True), ("intersection", True), ("highway", False)):
        road = _driven(scenario, 0, 4, 10, 0.0).unwrapped.road
        kept = sim_actors.neighbour_candidates(road, road.vehicles[0].lane_index)
        assert (kept is not None) == large
        if large:
            assert len(kept[0]) + len(kept[1]) < len(road.vehicles) + len(road.objects)


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_neighbours_at_the_edge_of_on_lane_equal_the_stock_search(scenario):
    # Two actors only, the second just inside or outside `on_lane(margin=1)` of each lane: the
    # stock search finds it exactly when it is inside, and the bounded search must agree.
    road = _driven(scenario, 0, 6, 5, 0.0).unwrapped.road
    asking, placed = road.vehicles[0], road.vehicles[1]
    road.vehicles, road.objects = [asking, placed], []
    found = 0
    for index in _lane_indexes(road.network):
        lane = road.network.get_lane(index)
        edge = lane.width / 2 + 1.0
        spots = [(lane.length / 2, side * (edge + d)) for side in (-1, 1) for d in (-1e-3, 1e-3)]
        spots += [
            (-lane.VEHICLE_LENGTH + 1e-3, 0.0),
            (lane.length + lane.VEHICLE_LENGTH - 1e-3, 0.0),
        ]
        for s, lat in spots:
            placed.position = lane.position(s, lat)
            want = Road.neighbour_vehicles(road, asking, index)
            assert road.neighbour_vehicles(asking, index) == want, (index, s, lat)
            found += placed in want
    assert found > 0
