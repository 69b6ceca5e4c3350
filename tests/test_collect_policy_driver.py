"""A saved TF++-style policy as `vlaad collect`'s failing agent (``--failing-agent-checkpoint``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_collect import TINY as COLLECT_TINY

from vlaad_plugin.collect import CollectConfig, collect_shard, make_shards
from vlaad_plugin.collect.config import PRESETS
from vlaad_plugin.collect.shards import make_agent
from vlaad_plugin.policies import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.tfpp.agent import TFPPAgentFactory, collection_driver
from vlaad_plugin.sim.env import make_env, render_frame

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
torch.set_num_threads(1)

DRIVER = "vlaad_plugin.recipes.tfpp.agent:collection_driver"
# test_collect's tiny collection at the policy's clocks (20 Hz control, 32 px frames), with
# clips short enough for the untrained policy's crash ~2 s in
TINY = {
    **COLLECT_TINY,
    "control_hz": 20,
    "simulation_hz": 20,
    "failure_max_s": 4.0,
    "clip_frames": 8,
    "base_range_s": (0.25, 1.75),
}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    policy = TFPPStylePolicy(TFPPConfig.tiny(image_size=32, use_target_point=True))
    path = tmp_path_factory.mktemp("policy") / "pretrained"
    policy.save_pretrained(path)
    return str(path)


def _env(**kw):
    kw = {"frame_size": 32, "control_hz": 20, "simulation_hz": 20, **kw}
    env = make_env("highway-blocked", variant=0, observation="none", **kw)
    env.reset(seed=3)
    return env


def test_the_driver_acts_as_the_closed_loop_agent_on_its_own_render(checkpoint):
    driver = collection_driver(seed=123, checkpoint=checkpoint)
    agent = TFPPAgentFactory(checkpoint).build()
    driver.reset()
    agent.reset()
    a, b = _env(), _env()
    for _ in range(15):
        got = driver(a)
        want = agent.act(b, render_frame(b))
        np.testing.assert_array_equal(got, want)
        a.step(got)
        b.step(want)


def test_the_driver_refuses_an_env_at_other_clocks_or_frame_sizes(checkpoint):
    driver = collection_driver(seed=0, checkpoint=checkpoint)
    driver.reset()
    with pytest.raises(ValueError, match="32 px frames at 20 Hz.*64 px at 20 Hz"):
        driver(_env(frame_size=64))
    with pytest.raises(ValueError, match=r"control_hz=20"):
        driver(_env(control_hz=4, simulation_hz=4))


def test_the_checkpoint_is_handed_to_the_factory_and_films_the_policy(checkpoint, tmp_path):
    cfg = CollectConfig(**TINY, failing_agent=DRIVER, failing_agent_checkpoint=checkpoint)
    shard = next(s for s in make_shards(cfg) if s.role == "failure")
    driver = make_agent(cfg, shard)
    assert driver.agent.inner.policy.config.image_size == 32
    recs = collect_shard(cfg, shard, tmp_path / "c")
    assert recs and all(r.agent == "collection_driver" for r in recs)
    assert cfg.to_dict()["failing_agent_checkpoint"] == checkpoint


def test_failing_agent_checkpoint_is_checked_and_absent_by_default():
    assert "failing_agent_checkpoint" not in CollectConfig(**TINY).to_dict()
    with pytest.raises(ValueError, match="only a 'module:factory' failing agent"):
        CollectConfig(**TINY, failing_agent_checkpoint="/some/dir")
    with pytest.raises(TypeError, match="failing_agent_checkpoint: expected a directory"):
        CollectConfig(**TINY, failing_agent=DRIVER, failing_agent_checkpoint=3)


def test_the_policy_preset_is_quick_driven_by_the_failing_agent_alone():
    policy, quick = PRESETS["policy"], PRESETS["quick"]
    assert {s.role for s in make_shards(policy)} == {"failure"}  # no expert episodes
    configs = {(s.split, s.scenario, s.variant) for s in make_shards(quick)}
    assert {(s.split, s.scenario, s.variant) for s in make_shards(policy)} == configs
    assert (policy.control_hz, policy.failing_normal_clips, policy.record_oracle) == (20, 3, True)
