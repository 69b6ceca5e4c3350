"""highway-env scenarios: spaces, check_env, frames (no label leak), infractions, determinism."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.sim import SCENARIOS, Pedestrian, ego_frame, make_env, render_frame
from vlaad_plugin.sim.clocks import check_simulation_hz
from vlaad_plugin.sim.env import NullObservation

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

ZERO = np.zeros(2, np.float32)
FAST = {"control_hz": 4, "simulation_hz": 8, "frame_hz": 4}  # coarse clocks keep tests quick


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_check_env_every_scenario(scenario):
    env = make_env(scenario, seed=3, frame_size=64, **FAST)
    check_env(env, skip_render_check=True)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    env.close()


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_frames_vary_and_auto_render_stays_off(scenario):
    env = make_env(scenario, seed=0, frame_size=64, observation="none", **FAST)
    env.reset()
    frames = []
    for _ in range(3):
        frames.append(render_frame(env))
        for _ in range(2):
            env.step(np.array([0.2, 0.0], np.float32))
        assert env.unwrapped.enable_auto_render is False
    f = np.stack(frames)
    assert f.shape == (3, 64, 64, 3) and f.dtype == np.uint8
    assert f.std() > 5.0  # not a constant (black) frame
    assert not np.array_equal(f[0], f[-1])  # the scene moves
    env.close()


def test_crashed_vehicles_are_not_painted_red():
    env = make_env("highway", seed=1, frame_size=96, observation="none")
    env.reset()
    u = env.unwrapped
    before = render_frame(env)
    for v in u.road.vehicles:
        v.crashed = True
    after = render_frame(env)
    np.testing.assert_array_equal(before, after)
    assert all(v.crashed for v in u.road.vehicles)  # flags restored after drawing


def test_same_seed_same_frames_and_log():
    def run():
        env = make_env("intersection", seed=11, frame_size=64, observation="none", **FAST)
        env.reset()
        frames = []
        for t in range(12):
            env.step(np.array([0.5, 0.05], np.float32))
            if t % 2 == 1:
                frames.append(render_frame(env))
        return np.stack(frames), env.infraction_log

    (f1, log1), (f2, log2) = run(), run()
    np.testing.assert_array_equal(f1, f2)
    assert log1 == log2


def _place_ahead(env, obj_factory, gap=7.0):
    u = env.unwrapped
    ego = u.vehicle
    lane = ego.lane
    s, _ = lane.local_coordinates(ego.position)
    u.road.vehicles = [ego]
    obj = obj_factory(u.road, lane.position(s + gap, 0.0), lane.heading_at(s + gap))
    return obj


@pytest.mark.parametrize("kind", ["vehicle", "pedestrian", "layout"])
def test_infraction_log_fields(kind):
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.objects import Obstacle

    env = make_env("highway", seed=2, observation="none", terminate_on_collision=False)
    env.reset()
    u = env.unwrapped

    def factory(road, pos, heading):
        if kind == "vehicle":
            v = IDMVehicle(road, pos, heading, speed=0.0)
            road.vehicles.append(v)
            return v
        if kind == "pedestrian":
            p = Pedestrian(road, pos, np.array([0.0, 1.0]), span=0.5, walk_speed=0.01)
        else:
            p = Obstacle(road, pos, heading)
        road.objects.append(p)
        return p

    obj = _place_ahead(env, factory)
    log = []
    for _ in range(40):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
        log += info["infractions"]
        if log:
            break
    assert log, "no collision happened"
    assert len(log) == 1, log  # one contact, one infraction
    first = log[0]
    assert first["type"] == kind
    assert first["tick"] == env.tick and first["frame"] == -(-env.tick // 5)
    assert first["scenario"] == "highway/v0" and first["seed"] == 2
    assert first["other_id"] == obj.vlaad_id
    assert first["rel_position"][0] > 0  # the other was ahead
    assert "type=" in first["message"] and f"id={obj.vlaad_id}" in first["message"]
    assert first["secondary"] is False
    assert env.infraction_log[0] == first
    # terminate_on_collision=False keeps the episode going after the crash
    assert not term
    _, _, term, _, _ = env.step(ZERO)
    assert not term and u.vehicle.crashed


def test_a_contact_logged_from_both_sides_is_one_infraction():
    env = make_env("highway", seed=2, observation="none")
    env.reset()
    u = env.unwrapped
    ego, other = u.vehicle, next(v for v in u.road.vehicles if v is not u.vehicle)
    # Both vehicles of a predicted overlap crash in their own sub-step: (ego, other), (other, ego).
    u.road.contacts = [(1, ego, other), (1, other, ego), (1, ego, None), (1, ego, None)]
    new = env._collect_infractions()
    assert [i["type"] for i in new] == ["vehicle", "layout"]
    assert new[0]["other_id"] is not None and new[1]["other_class"] == "static.unknown"


def test_offroad_is_an_infraction():
    env = make_env("highway", seed=4, observation="none")
    env.reset()
    env.unwrapped.road.vehicles = [env.unwrapped.vehicle]
    for _ in range(200):
        _, _, term, _, info = env.step(np.array([0.0, 0.6], np.float32))
        if term:
            break
    assert term
    assert env.infraction_log[0]["type"] == "offroad"
    assert "left the road" in env.infraction_log[0]["message"]


def test_pedestrians_walk_in_urban_scenes():
    env = make_env("intersection", seed=5, observation="none", **FAST)
    env.reset()
    peds = [o for o in env.unwrapped.road.objects if isinstance(o, Pedestrian)]
    assert len(peds) == 4  # one per crossing in variant 0
    start = np.stack([p.position.copy() for p in peds])
    for _ in range(40):
        env.step(ZERO)
    assert np.abs(np.stack([p.position for p in peds]) - start).max() > 1.0


def test_rgb_observation_and_multi_agent():
    env = make_env("highway", seed=0, frame_size=48, observation="rgb")
    obs, _ = env.reset()
    assert (
        obs.shape == (48, 48, 3) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    )
    multi = make_env("intersection", seed=0, controlled_vehicles=2, observation="none", **FAST)
    multi.reset()
    assert len(multi.controlled) == 2
    _, _, _, _, info = multi.step((ZERO, ZERO))
    assert info["tick"] == 1
    with pytest.raises(ValueError, match=r"expected a tuple of 2 arrays of shape \(2,\)"):
        multi.step(ZERO)


def test_argument_errors():
    with pytest.raises(ValueError, match="unknown scenario 'motorway'; expected one of"):
        make_env("motorway")
    with pytest.raises(ValueError, match="whole multiple of control_hz"):
        make_env("highway", control_hz=20, simulation_hz=30)
    with pytest.raises(ValueError, match="frame_hz must divide control_hz"):
        make_env("highway", control_hz=10, simulation_hz=10)
    with pytest.raises(ValueError, match=r"unknown highway-env config key\(s\) \['lanes_cout'\]"):
        make_env("highway", lanes_cout=3)
    with pytest.raises(ValueError, match="variant expected in"):
        make_env("highway", variant=99)
    env = make_env("highway", observation="none")
    env.reset()
    with pytest.raises(ValueError, match=r"expected shape \(2,\)"):
        env.step(np.zeros(3, np.float32))


def test_ego_frame_axes():
    # heading 0 drives +x; highway-env's y points to the vehicle's right, so -y is left
    pts = ego_frame([10.0, 0.0], 0.0, [[15.0, 0.0], [10.0, -3.0]])
    np.testing.assert_allclose(pts, [[5.0, 0.0], [0.0, 3.0]], atol=1e-12)
    pts = ego_frame([0.0, 0.0], np.pi / 2, [[0.0, 4.0]])  # heading +y: forward is +y
    np.testing.assert_allclose(pts, [[4.0, 0.0]], atol=1e-12)


def test_rates_object_equals_the_rate_keywords():
    """`make_env(rates=Rates(...))` is the same env as the ``control_hz`` / ``frame_hz`` keywords."""
    by_rates = make_env("highway", seed=5, frame_size=32, rates=Rates(4, 4), simulation_hz=8)
    by_keywords = make_env("highway", seed=5, frame_size=32, **FAST)
    assert by_rates.rates == by_keywords.rates == Rates(control_hz=4.0, frame_hz=4.0)
    assert (by_rates.control_hz, by_rates.frame_stride) == (4.0, 1)
    for env in (by_rates, by_keywords):
        env.reset()
        for _ in range(3):
            env.step(ZERO)
    np.testing.assert_array_equal(render_frame(by_rates), render_frame(by_keywords))
    assert make_env("highway").rates == DEFAULT_RATES
    with pytest.raises(ValueError, match="pass rates= or control_hz=/frame_hz=, not both"):
        make_env("highway", rates=DEFAULT_RATES, control_hz=20)
    with pytest.raises(TypeError, match="rates: expected a vlaad_plugin.rates.Rates"):
        make_env("highway", rates=(20, 4))


def test_check_simulation_hz_and_null_observation():
    check_simulation_hz(Rates(4, 4), 8)
    with pytest.raises(ValueError, match="whole multiple of control_hz"):
        check_simulation_hz(Rates(4, 4), 6)
    with pytest.raises(ValueError, match="expected whole numbers"):
        check_simulation_hz(Rates(2.5, 0.5), 5)
    env = make_env("highway", observation="none", **FAST)
    obs, _ = env.reset(seed=0)
    assert isinstance(env.unwrapped.observation_type, NullObservation)
    assert obs.shape == (1,) and obs.dtype == np.float32
