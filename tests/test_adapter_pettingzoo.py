"""Multi-agent env (`sim.multiagent`, via `adapters.pettingzoo`): PettingZoo API, batched risk."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
pytest.importorskip("highway_env")

from _backends import MeanBackend  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

from vlaad_plugin import RiskToken  # noqa: E402
from vlaad_plugin.adapters.pettingzoo import parallel_env  # noqa: E402
from vlaad_plugin.sim.env import render_frame  # noqa: E402


def make(token=None, n_agents=3, **kwargs):
    return parallel_env(
        "highway",
        n_agents=n_agents,
        token=token,
        frame_size=48,
        duration_s=1.5,
        control_hz=4,
        simulation_hz=12,
        vehicles_count=6,
        **kwargs,
    )


def test_parallel_api_test_passes():
    env = make(RiskToken(MeanBackend(), frame_stride=2))
    parallel_api_test(env, num_cycles=12)
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(infos) == set(env.possible_agents)
    for agent, o in obs.items():
        assert env.observation_space(agent).contains(o)
        assert o["risk"].dtype == np.float32


def test_each_agent_gets_its_own_frames_scored_in_one_batched_call():
    token = RiskToken(MeanBackend(), frame_stride=1)
    env = make(token)
    refs = [RiskToken(MeanBackend(), frame_stride=1) for _ in env.possible_agents]
    obs, _ = env.reset(seed=3)
    token.reset_stats()
    for step in range(4):
        frames = [render_frame(env.env, vehicle=v) for v in env.vehicles]
        if step == 0:
            assert not np.array_equal(frames[0], frames[1])  # centred on different vehicles
        for i, agent in enumerate(env.possible_agents):
            expected = refs[i].step(frames[i])
            if agent in obs:
                assert obs[agent]["risk"][0] == pytest.approx(expected, abs=1e-6)
        if not env.agents:
            break
        obs, rewards, terms, truncs, infos = env.step(
            {a: np.zeros(2, np.float32) for a in env.agents}
        )
        assert set(rewards) == set(terms) == set(truncs) == set(infos)
        assert all(np.isfinite(r) for r in rewards.values())
    assert token.stats["forward_passes"] == token.stats["ticks"]  # one batched forward per tick
    assert token.num_streams == len(env.possible_agents)


def test_without_token_risk_is_zero_and_bad_arguments_raise():
    env = make(None, n_agents=2)
    obs, _ = env.reset(seed=1)
    assert all(o["risk"][0] == 0.0 for o in obs.values())
    with pytest.raises(ValueError, match="not live"):
        env.step({"agent_9": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="n_agents"):
        parallel_env("highway", n_agents=0)
    with pytest.raises(TypeError, match="expected a RiskToken"):
        parallel_env("highway", n_agents=2, token=object())


def test_parallel_env_lives_in_the_simulator_and_keeps_its_import_path():
    from vlaad_plugin.adapters import pettingzoo as entry
    from vlaad_plugin.sim import multiagent

    assert entry.parallel_env is multiagent.parallel_env
    assert entry.HighwayParallelEnv is multiagent.HighwayParallelEnv
    assert "vlaad_plugin.sim.multiagent" in entry.__doc__
