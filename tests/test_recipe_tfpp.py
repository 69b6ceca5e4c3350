"""The TF++ recipe: demonstration datasets, behaviour cloning, causal risk and 5-epoch fine-tuning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaad_plugin.adapters.tfpp import is_risk_injected
from vlaad_plugin.policies import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset, compute_risk
from vlaad_plugin.recipes.tfpp.episodes import (
    EpisodeConfig,
    collect_demonstrations,
    collect_policy_states,
)
from vlaad_plugin.recipes.tfpp.training import BCConfig, finetune, pretrain, train_bc

torch.set_num_threads(1)
CFG = TFPPConfig.tiny()


def _synthetic(n_episodes: int = 3, length: int = 12, seed: int = 0) -> DrivingDataset:
    """Waypoints depend on speed and command, so the policy can learn them."""
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    speed = rng.uniform(5, 30, n).astype(np.float32)
    command = rng.integers(0, 4, n)
    steps = np.arange(1, CFG.num_waypoints + 1, dtype=np.float32) * 0.5
    lateral = np.array([0.0, 1.0, -1.0, 0.5], dtype=np.float32)[command]
    waypoints = np.stack(
        [speed[:, None] * steps[None], lateral[:, None] * steps[None] ** 2], axis=-1
    )  # (N, W, 2)
    return DrivingDataset(
        {
            "frames": rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
            "speed": speed,
            "command": command,
            "waypoints": waypoints,
            "target_speed": np.clip(speed + rng.normal(0, 2, n), 0, 30),
            "episode": np.repeat(np.arange(n_episodes), length),
            "tick": np.tile(np.arange(length) * 5, n_episodes),
            "source": np.zeros(n, dtype=np.int64),
        },
        {"kind": "synthetic"},
    )


@pytest.fixture(scope="module")
def token():
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    return RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=0), frame_stride=1)


@pytest.fixture(scope="module")
def pretrained():
    data = _synthetic(seed=1)
    policy, result = pretrain(
        data, CFG, epochs=2, config=BCConfig(batch_size=8, lr=1e-3), seed=0, log=None
    )
    return policy, result


def test_dataset_validation_and_roundtrip(tmp_path):
    data = _synthetic()
    with pytest.raises(ValueError, match="missing \\['tick'\\]"):
        DrivingDataset({k: v for k, v in data.arrays.items() if k != "tick"})
    with pytest.raises(ValueError, match="unknown \\['bogus'\\]"):
        DrivingDataset({**data.arrays, "bogus": np.zeros(len(data))})
    with pytest.raises(ValueError, match="must have 36 rows"):
        DrivingDataset({**data.arrays, "speed": np.zeros(5)})
    path = data.save(tmp_path / "demo.safetensors")
    assert (tmp_path / "demo.safetensors.json").is_file()
    back = DrivingDataset.load(path)
    assert back.meta == {"kind": "synthetic"}
    for k in data.arrays:
        np.testing.assert_array_equal(back[k], data[k])
    both = DrivingDataset.concat([data, back])
    assert len(both) == 2 * len(data)
    assert len(both.episodes()) == 6
    assert all(np.all(np.diff(both["tick"][e]) > 0) for e in both.episodes())


def test_train_bc_counts_every_step_and_records_config(pretrained):
    policy, result = pretrained
    assert result.epochs == 2 and result.steps == result.expected_steps == 2 * 5  # 36 rows / 8
    assert policy.metadata["train_config"]["batch_size"] == 8
    assert not policy.training
    with pytest.raises(ValueError, match="epochs must be an int >= 1, got 0"):
        train_bc(policy, _synthetic(), epochs=0)


def test_inject_exact_on_trained_policy(pretrained):
    from vlaad_plugin.adapters.tfpp import inject_risk

    policy, _ = pretrained
    patched = inject_risk(policy).eval()
    data = _synthetic(seed=4)
    args = [torch.from_numpy(data[k]) for k in ("frames", "speed", "command")]
    with torch.no_grad():
        ref = policy(*args)
        for risk in (0.0, 1.0, torch.rand(len(data))):
            out = patched(*args, risk=risk)
            assert float((out.waypoints - ref.waypoints).abs().max()) <= 1e-5
            assert float((out.speed_logits - ref.speed_logits).abs().max()) <= 1e-5


def test_train_bc_input_errors(pretrained):
    policy, _ = pretrained
    data = _synthetic()
    bad = data.with_column("waypoints", data["waypoints"][:, :2])
    with pytest.raises(ValueError, match="2 waypoints per row but the policy predicts 4"):
        train_bc(policy, bad, epochs=1, log=None)
    with pytest.raises(ValueError, match="apply inject_risk first"):
        train_bc(policy, data, epochs=1, risk=np.zeros(len(data)), log=None)


def test_compute_risk_is_causal_and_matches_single_stream(token):
    data = _synthetic(n_episodes=3, length=10, seed=2)
    risk = compute_risk(data, token, batch_episodes=2)
    assert risk.shape == (30,) and risk.dtype == np.float32
    assert np.all((risk >= 0) & (risk <= 1))
    # Same as stepping one token over episode 1 alone.
    rows = data.episodes()[1]
    token.reset()
    alone = np.array([token.step(data["frames"][r]) for r in rows], dtype=np.float32)
    np.testing.assert_allclose(risk[rows], alone, atol=1e-6)
    # Changing frames after tick 4 of every episode leaves the risk up to tick 4 unchanged.
    frames = data["frames"].copy()
    later = data["tick"] > 20
    frames[later] = 255 - frames[later]
    risk2 = compute_risk(data.with_column("frames", frames), token, batch_episodes=2)
    np.testing.assert_array_equal(risk2[~later], risk[~later])
    assert not np.allclose(risk2[later], risk[later])
    # Rows stored at 4 Hz need a token stepped once per row (frame_stride 1), not 5.
    from vlaad_plugin import RiskToken

    at_4hz = DrivingDataset(data.arrays, {"collect": {"store_every": 5}})
    assert compute_risk(at_4hz, token).shape == (30,)
    with pytest.raises(ValueError, match="needs frame_stride=1 .* got frame_stride=5"):
        compute_risk(at_4hz, RiskToken(token.backend, frame_stride=5))


def test_finetune_with_token_moves_risk_weights_and_lowers_loss(pretrained, token):
    policy, _ = pretrained
    data = _synthetic(seed=3)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    tuned, result = finetune(policy, data, token=token, log=None)
    assert is_risk_injected(tuned) and not is_risk_injected(policy)
    assert result.epochs == 5 and result.steps == result.expected_steps == 5 * 5
    assert result.config["lr"] == 1e-4 and result.config["batch_size"] == 8  # recorded config
    assert result.history[-1]["loss"] < result.history[0]["loss"]
    assert float(tuned.risk_encoder[2].weight.detach().abs().sum()) > 0  # zero-init layer moved
    for k, v in policy.state_dict().items():  # the pretrained policy is untouched
        assert torch.equal(v, before[k])
    assert tuned.metadata["finetune"] == {
        "epochs": 5,
        "lr": 1e-4,
        "steps": 25,
        "rows": len(data),
        "with_risk": True,
        "cross_attention_dropout": 0.0,  # same dropout masks in every row
    }


def test_finetune_without_token_is_the_control(pretrained, tmp_path):
    policy, _ = pretrained
    tuned, result = finetune(policy, _synthetic(seed=3), log=None)
    assert not is_risk_injected(tuned)
    assert result.epochs == 5 and result.history[-1]["loss"] < result.history[0]["loss"]
    tuned.save_pretrained(tmp_path / "ft")
    back = TFPPStylePolicy.from_pretrained(tmp_path / "ft")
    assert back.metadata["finetune"]["with_risk"] is False
    with pytest.raises(ValueError, match="either token= or risk="):
        finetune(policy, _synthetic(), token=object(), risk=np.zeros(36), log=None)


class _StubExpert:
    """Keeps the lane at constant speed; plan = straight line at the current speed."""

    def __init__(self) -> None:
        self.plans = 0

    def act(self, env):
        return np.zeros(2, dtype=np.float32)

    def plan(self, env, horizon_ticks, every=5):
        self.plans += 1
        v = float(env.unwrapped.vehicle.speed)
        n = horizon_ticks // every - 1  # one short: the loop must pad
        t = np.arange(1, n + 1) * every / 20.0
        return np.stack([v * t, np.zeros(n)], axis=1), v


def test_collect_demonstrations_and_policy_states():
    cfg = EpisodeConfig(episodes=2, num_waypoints=4, max_ticks=11, frame_size=32, seed=3)
    expert = _StubExpert()
    demo = collect_demonstrations(cfg, expert=expert, log=None)
    assert len(demo) == 2 * 3 and expert.plans == 6  # ticks 0, 5, 10 of each episode
    assert demo["frames"].shape == (6, 32, 32, 3) and demo["frames"].std() > 0
    assert demo["waypoints"].shape == (6, 4, 2)
    np.testing.assert_array_equal(demo["waypoints"][:, 3], demo["waypoints"][:, 2])  # padded
    assert demo["tick"].tolist() == [0, 5, 10] * 2 and set(demo["source"].tolist()) == {0}
    assert demo.meta["collect"]["num_waypoints"] == 4
    policy = TFPPStylePolicy(CFG, seed=0)
    states = collect_policy_states(policy, cfg, expert=expert, log=None)
    # A random policy may crash before tick 5; every episode still stores its tick-0 state.
    assert 2 <= len(states) <= 6 and set(states["source"].tolist()) == {1}
    assert states.meta["source"] == "policy" and sorted(set(states["episode"].tolist())) == [0, 1]
    both = DrivingDataset.concat([demo, states])
    assert len(both.episodes()) == 4
