"""Windowed-integral PID / pure-pursuit controller and the closed-loop TFPPAgent."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.policies import ControllerConfig, TFPPAgent, TFPPConfig, TFPPStylePolicy
from vlaad_plugin.policies.controller import WaypointController, WindowedPID

torch.set_num_threads(1)


def _straight(n: int = 8, spacing: float = 2.5, y: float = 0.0) -> np.ndarray:
    return np.stack([np.arange(1, n + 1) * spacing, np.full(n, y)], axis=1)


def test_config_validation():
    with pytest.raises(
        ValueError, match="ControllerConfig.steer_window: expected an int >= 1, got 0"
    ):
        ControllerConfig(steer_window=0)
    with pytest.raises(
        ValueError, match="ControllerConfig.brake_ratio: expected a number > 1.0, got 1.0"
    ):
        ControllerConfig(brake_ratio=1.0)
    with pytest.raises(ValueError, match="unknown keys \\['kp'\\]"):
        ControllerConfig.from_dict({"kp": 1.0})
    with pytest.raises(ValueError, match="steering_sign: expected one of"):
        ControllerConfig(steering_sign=0.5)
    with pytest.raises(ValueError, match="waypoints must be \\(W, 2\\)"):
        WaypointController()(np.zeros(4), 10.0, 10.0)


def test_windowed_integral_forgets():
    pid = WindowedPID(kp=0.0, ki=1.0, kd=0.0, window=3)
    outs = [pid.step(e) for e in (3.0, 3.0, 3.0, 0.0, 0.0, 0.0)]
    assert outs[2] == pytest.approx(3.0)
    assert outs[-1] == pytest.approx(0.0)  # the window slid past the old errors
    pid.step(6.0)
    pid.reset()
    assert pid.step(0.0) == 0.0


def test_straight_path_and_speed_tracking():
    ctrl = WaypointController()
    a = ctrl(_straight(), target_speed=25.0, speed=20.0)
    assert a.dtype == np.float32 and a.shape == (2,)
    assert a[0] > 0 and a[1] == pytest.approx(0.0, abs=1e-6)
    ctrl.reset()
    assert ctrl(_straight(), target_speed=15.0, speed=20.0)[0] < 0
    ctrl.reset()
    assert ctrl(_straight(), target_speed=0.0, speed=5.0)[0] == -1.0  # hard brake


def test_steering_sign_left_path():
    # Ego frame y is left; highway-env's positive steering turns right -> negative action.
    ctrl = WaypointController()
    assert ctrl(_straight(y=2.0), 20.0, 20.0)[1] < 0
    ctrl.reset()
    assert ctrl(_straight(y=-2.0), 20.0, 20.0)[1] > 0


@settings(max_examples=25, deadline=None)
@given(
    wp=st.lists(
        st.tuples(st.floats(-50, 50, allow_nan=False), st.floats(-50, 50, allow_nan=False)),
        min_size=1,
        max_size=10,
    ),
    target=st.floats(0, 40, allow_nan=False),
    speed=st.floats(0, 40, allow_nan=False),
)
def test_action_always_in_range(wp, target, speed):
    action = WaypointController()(np.array(wp), target, speed)
    assert action.shape == (2,) and np.isfinite(action).all()
    assert np.all(np.abs(action) <= 1.0)


def test_closed_loop_lane_change_on_highway_env_dynamics():
    """Real highway-env bicycle model: follow a path into the left lane and reach 25 m/s."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    road = Road(RoadNetwork.straight_road_network(3), np_random=np.random.RandomState(0))
    ego = Vehicle(road, position=[0.0, 4.0], heading=0.0, speed=20.0)
    ctrl = WaypointController()
    cfg, dt = ctrl.config, 0.05
    for _ in range(200):  # 10 s at 20 Hz
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        xs = ego.position[0] + np.arange(1, 9) * 2.5
        rel = np.stack([xs - ego.position[0], np.zeros(8) - ego.position[1]], axis=1)  # lane 0
        fwd = rel @ np.array([c, s])
        right = rel @ np.array([-s, c])
        wp = np.stack([fwd, -right], axis=1)  # ego frame, y left
        acc, steer = ctrl(wp, target_speed=25.0, speed=ego.speed)
        ego.act({"acceleration": acc * cfg.max_acceleration, "steering": steer * cfg.max_steering})
        ego.step(dt)
    assert abs(ego.position[1]) < 0.3  # moved 4 m left, onto lane 0's centre line
    assert abs(ego.heading) < 0.05
    assert ego.speed == pytest.approx(25.0, abs=0.5)


# ---- agent ---------------------------------------------------------------------------------------
def test_agent_without_token():
    policy = TFPPStylePolicy(TFPPConfig.tiny(), seed=0)
    agent = TFPPAgent(policy)
    agent.reset()
    frame = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    action = agent.act(frame, speed=20.0, command=1)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    assert agent.last["waypoints"].shape == (4, 2) and agent.last["risk"] is None
    with pytest.raises(ValueError, match="frame must be \\(H, W, 3\\) uint8"):
        agent.act(frame.astype(np.float32), 20.0)


def test_agent_act_env_on_highway_env():
    from vlaad_plugin.sim.env import make_env

    env = make_env("highway", frame_size=32)
    env.reset(seed=0)
    agent = TFPPAgent(TFPPStylePolicy(TFPPConfig.tiny(), seed=0))
    agent.reset()
    for _ in range(3):
        _, _, terminated, truncated, _ = env.step(agent.act_env(env))
        if terminated or truncated:
            break
    assert agent.last["waypoints"].shape == (4, 2) and np.all(np.abs(agent.last["action"]) <= 1)
    # A target-point policy gets the route's target point from the env, as in training.
    agent = TFPPAgent(TFPPStylePolicy(TFPPConfig.tiny(use_target_point=True), seed=0))
    agent.reset()
    assert agent.act_env(env).shape == (2,)
    env.close()


def test_agent_with_token_steps_every_tick():
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
    from vlaad_plugin.adapters.tfpp import inject_risk

    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0)
    token = RiskToken(scorer, frame_stride=5)
    policy = TFPPStylePolicy(TFPPConfig.tiny(image_size=64, encoder_channels=(8, 16, 16, 16)))
    with pytest.raises(ValueError, match="apply .*inject_risk"):
        TFPPAgent(policy, token=token)
    agent = TFPPAgent(inject_risk(policy), token=token)
    agent.reset()
    rng = np.random.default_rng(1)
    for _ in range(6):
        agent.act(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), speed=10.0)
        assert 0.0 <= agent.last["risk"] <= 1.0
    assert token.stats["ticks"] == 6
    agent.reset()
    assert token.num_streams is None and agent.last == {}  # the episode's frames are forgotten
