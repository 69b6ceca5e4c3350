"""The LeRobot recipe: the data the ACT rows learn from is what they see in closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.recipes.lerobot import agent as la
from vlaad_plugin.recipes.lerobot import stages as ls

STRIDE = DEFAULT_RATES.frame_stride


@settings(max_examples=40, deadline=None)
@given(
    side=st.integers(16, 160),
    max_side=st.integers(8, 96),
    seed=st.integers(0, 2**16),
)
def test_policy_image_is_the_block_mean(side, max_side, seed):
    frame = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    out = la.policy_image(frame, max_side)
    k = max(1, math.ceil(side / max_side))
    s = side // k
    assert out.shape == (s, s, 3) and out.dtype == np.uint8 and s <= max(max_side, 1)
    i, j = np.random.default_rng(seed + 1).integers(0, s, 2)
    block = frame[i * k : (i + 1) * k, j * k : (j + 1) * k].astype(np.float64)
    np.testing.assert_array_equal(out[i, j], np.rint(block.mean(axis=(0, 1))).astype(np.uint8))
    if k == 1:
        np.testing.assert_array_equal(out, frame)


def test_policy_image_rejects_bad_frames():
    with pytest.raises(ValueError, match="uint8"):
        la.policy_image(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        la.policy_image(np.zeros((64, 64), np.uint8))


@pytest.fixture(scope="module")
def tiny_token_factory():
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0)
    return lambda: RiskToken(scorer, frame_stride=STRIDE)


@settings(max_examples=12, deadline=None)
@given(ticks=st.integers(1, 23), seed=st.integers(0, 2**16))
def test_dataset_risk_equals_the_closed_loop_token(tiny_token_factory, ticks, seed):
    """The risk written into the fine-tuning set (`risk_for_episode`, from the 4 Hz frames only)
    equals, at every tick, the risk of a token stepped with every 20 Hz frame as `_ACTAgent`
    does in closed loop."""
    frames = np.random.default_rng(seed).integers(0, 256, (ticks, 32, 32, 3), dtype=np.uint8)
    episode = {"frames": frames[::STRIDE], "action": np.zeros((ticks, 2), np.float32)}
    stored = ls.risk_for_episode(tiny_token_factory(), episode)
    live = tiny_token_factory()
    live.reset()
    closed_loop = np.array([float(live.step(f)) for f in frames], np.float32)
    np.testing.assert_array_equal(stored, closed_loop)


def test_risk_for_episode_needs_the_rollout_stride(tiny_token_factory):
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=0), frame_stride=1)
    with pytest.raises(ValueError, match="frame_stride 5"):
        ls.risk_for_episode(token, {"frames": np.zeros((1, 32, 32, 3), np.uint8), "action": [0]})


def test_expert_episode_matches_the_agents_observation():
    """Replaying a collected expert episode, the closed-loop agent's observation (image + state) at
    every query tick is the dataset's row, bit for bit."""
    import torch
    from lerobot.policies.act.modeling_act import ACTPolicy

    from vlaad_plugin.policies.expert import PrivilegedExpert
    from vlaad_plugin.sim.env import make_env, render_frame

    task = ls.ACTEpisodeTask("highway/v0", seed=123, seconds=0.8, frame_size=64)
    episode = ls.collect_episode(task)
    ticks = len(episode["action"])
    assert ticks == 16 and episode["image"].shape == (16, 64, 64, 3)
    assert episode["state"].shape == (16, len(la.STATE_NAMES)) and episode["frames"].shape[0] == 4
    assert int(episode["policy_ticks"]) == 0 and np.all(np.abs(episode["action"]) <= 1)

    agent = la.ACTAgent(ACTPolicy(la.act_config(64, tiny=True)), None, None)
    env = make_env(
        "highway", variant=0, frame_size=64, control_hz=20, simulation_hz=20, observation="none"
    )
    expert = PrivilegedExpert()
    try:
        env.reset(seed=123)
        for t in range(ticks):
            frame = render_frame(env)
            obs = agent.observation(env, frame, None)
            want = torch.from_numpy(episode["image"][t]).permute(2, 0, 1).float() / 255.0
            torch.testing.assert_close(obs["observation.image"], want, rtol=0, atol=0)
            np.testing.assert_array_equal(obs["observation.state"].numpy(), episode["state"][t])
            if t % STRIDE == 0:
                np.testing.assert_array_equal(frame, episode["frames"][t // STRIDE])
            env.step(expert.act(env))
    finally:
        env.close()


def test_episode_task_validation():
    with pytest.raises(ValueError, match="policy_dir"):
        ls.ACTEpisodeTask("highway/v0", 0, 1.0, 64, beta=0.5)
    with pytest.raises(ValueError, match="beta"):
        ls.ACTEpisodeTask("highway/v0", 0, 1.0, 64, beta=1.5)


def test_agent_rejects_temporal_ensembling():
    import dataclasses

    from lerobot.policies.act.modeling_act import ACTPolicy

    cfg = dataclasses.replace(
        la.act_config(32, tiny=True), temporal_ensemble_coeff=0.01, n_action_steps=1
    )
    with pytest.raises(ValueError, match="temporal ensembling"):
        la.ACTAgent(ACTPolicy(cfg), None, None)
