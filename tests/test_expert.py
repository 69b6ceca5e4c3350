"""The privileged expert: actions, plans in the ego frame, no crash on seeded episodes; degraded agent."""

from __future__ import annotations

import numpy as np
import pytest

from vlaad_plugin.policies.expert import DegradedConfig, DegradedExpert, PrivilegedExpert
from vlaad_plugin.sim import make_env

FAST = {"control_hz": 4, "simulation_hz": 8, "frame_hz": 4}


def _drive(env, agent, ticks):
    for _ in range(ticks):
        _, _, term, trunc, _ = env.step(agent(env))
        if term or trunc:
            break
    return env


@pytest.mark.parametrize("scenario", ["highway", "intersection"])
def test_act_is_a_valid_action(scenario):
    env = make_env(scenario, seed=0, observation="none", **FAST)
    env.reset()
    a = PrivilegedExpert().act(env)
    assert a.shape == (2,) and a.dtype == np.float32
    assert np.all(np.abs(a) <= 1.0)
    assert env.action_space.contains(a)


def test_plan_is_in_ego_frame_and_does_not_advance_env():
    env = make_env("highway", seed=1, observation="none")
    env.reset()
    expert = PrivilegedExpert()
    _drive(env, expert, 10)
    u = env.unwrapped
    pos, t = u.vehicle.position.copy(), u.time
    wps = expert.plan(env, horizon_ticks=40, every=5)
    assert wps.shape == (8, 2) and wps.dtype == np.float32
    np.testing.assert_array_equal(u.vehicle.position, pos)
    assert u.time == t
    assert np.all(np.diff(wps[:, 0]) > 0)  # keeps moving forward
    speed = u.vehicle.speed
    assert abs(wps[-1, 0] - speed * 2.0) < 0.5 * speed * 2.0  # ~2 s of travel
    np.testing.assert_array_equal(wps, expert.plan(env, horizon_ticks=40, every=5))  # deterministic


def test_label_fields_and_target_speed():
    env = make_env("intersection", seed=2, observation="none", **FAST)
    env.reset()
    lab = PrivilegedExpert().label(env, horizon_ticks=8, every=2)
    assert lab["waypoints"].shape == (4, 2) and lab["speeds"].shape == (4,)
    assert lab["target_speed"] >= 0.0 and isinstance(lab["target_speed"], float)
    assert lab["action"].shape == (2,)
    with pytest.raises(ValueError, match=r"every \(9\) must be <= horizon_ticks \(8\)"):
        PrivilegedExpert().plan(env, horizon_ticks=8, every=9)


@pytest.mark.parametrize(
    ("scenario", "seed"), [("highway", 5), ("intersection", 7), ("roundabout", 3)]
)
def test_expert_drives_seeded_episode_without_crash(scenario, seed):
    env = make_env(scenario, seed=seed, observation="none", duration_s=8, **FAST)
    env.reset()
    _drive(env, PrivilegedExpert(), 10_000)
    assert not env.unwrapped.vehicle.crashed, env.infraction_log
    assert env.unwrapped.time > 4.0


def test_degraded_agent_is_deterministic_and_noisier():
    def actions(seed):
        env = make_env("highway", seed=3, observation="none", **FAST)
        env.reset()
        agent = DegradedExpert(DegradedConfig(grace_s=0.0), seed=seed)
        out = []
        for _ in range(10):
            a = agent(env)
            out.append(a)
            env.step(a)
        return np.stack(out)

    a1, a2, a3 = actions(0), actions(0), actions(1)
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, a3)


def test_degraded_config_validation():
    with pytest.raises(
        ValueError, match=r"DegradedConfig.steer_noise: expected a number >= 0.0 and <= 1.0, got 2"
    ):
        DegradedConfig(steer_noise=2)
    with pytest.raises(ValueError, match="distraction_s: expected 0 < min <= max"):
        DegradedConfig(distraction_s=(3.0, 1.0))
    with pytest.raises(ValueError, match="check_every: expected an int >= 1"):
        PrivilegedExpert(check_every=0)
