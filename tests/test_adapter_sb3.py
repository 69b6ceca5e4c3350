"""Tests for vlaad_plugin.adapters.sb3: exactness at init, checkers, vec == per-env, fine-tuning."""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
from _backends import MeanBackend  # noqa: E402
from gymnasium import spaces  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from stable_baselines3 import A2C, DQN, PPO, SAC, TD3  # noqa: E402

from vlaad_plugin import RiskToken  # noqa: E402
from vlaad_plugin.adapters import sb3 as ad  # noqa: E402

torch.set_num_threads(1)
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

ALGOS = {"PPO": PPO, "A2C": A2C, "DQN": DQN, "SAC": SAC, "TD3": TD3}
CONTINUOUS = {"PPO": False, "A2C": True, "DQN": False, "SAC": True, "TD3": True}
CASES = [(a, k) for a in ALGOS for k in ("Mlp", "Cnn")]


class PixelEnv(gym.Env):
    """Tiny deterministic env: vector or image observations, frames drawn from the state."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, image: bool = False, continuous: bool = False, horizon: int = 6):
        self.image, self.horizon, self.render_mode = image, horizon, "rgb_array"
        shape = (36, 36, 3)
        self.observation_space = (
            spaces.Box(0, 255, shape, np.uint8) if image else spaces.Box(-1, 1, (5,), np.float32)
        )
        self.action_space = (
            spaces.Box(-1, 1, (2,), np.float32) if continuous else spaces.Discrete(3)
        )
        self._state = np.zeros(5, np.float32)
        self.t = 0

    def _obs(self):
        if self.image:
            return np.full((36, 36, 3), int(128 + 100 * self._state[0]), np.uint8)
        return self._state.copy()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._state = self.np_random.uniform(-1, 1, 5).astype(np.float32)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self._state = np.clip(self._state + 0.1 * self.np_random.standard_normal(5), -1, 1).astype(
            np.float32
        )
        return self._obs(), float(self._state[0]), False, self.t >= self.horizon, {}

    def render(self):
        frame = np.zeros((32, 32, 3), np.uint8)
        frame[..., 0] = int(127 + 120 * self._state[0])
        frame[: 8 + self.t, :, 1] = 200
        return frame


def mean_token(stride: int = 1) -> RiskToken:
    return RiskToken(MeanBackend(), frame_stride=stride)


@functools.cache
def tiny_scorer():
    from vlaad_plugin import ScorerConfig, VLAADScorer

    return VLAADScorer(ScorerConfig.tiny(), seed=0).eval()


def build(algo: str, kind: str, **extra):
    env = PixelEnv(image=kind == "Cnn", continuous=CONTINUOUS[algo])
    policy_kwargs: dict = {"net_arch": [8]}
    if kind == "Cnn":
        policy_kwargs["features_extractor_kwargs"] = {"features_dim": 8}
        if algo in ("PPO", "DQN"):
            policy_kwargs.pop(
                "net_arch"
            )  # their CnnPolicy default net_arch=[]: heads read features
    kwargs: dict = {"seed": 0, "device": "cpu", "policy_kwargs": policy_kwargs}
    if algo in ("PPO", "A2C"):
        kwargs["n_steps"] = 8
    if algo == "PPO":
        kwargs["batch_size"] = 8
    if algo in ("DQN", "SAC", "TD3"):
        kwargs.update(buffer_size=64, learning_starts=0, batch_size=8)
    kwargs.update(extra)
    return ALGOS[algo](f"{kind}Policy", env, **kwargs)


@functools.cache
def pair(algo: str, kind: str):
    model = build(algo, kind)
    with torch.no_grad():  # non-trivial weights: a trained model, not SB3's zero-ish output init
        for p in model.policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    if algo == "SAC":
        model.log_ent_coef.data.fill_(-0.7)
    patched = ad.inject_risk(model)
    model.policy.set_training_mode(False)
    patched.policy.set_training_mode(False)
    return model, patched


def outputs(model, obs, actions) -> dict[str, torch.Tensor]:
    """Every output the rule covers: actions, distributions, values, Q-values, targets, critics."""
    p = model.policy
    out = {"action": p._predict(obs, deterministic=True).float()}
    if isinstance(model, PPO | A2C):
        dist = p.get_distribution(obs).distribution
        if isinstance(dist, torch.distributions.Categorical):
            out["logits"] = dist.logits
        else:
            out["mean"], out["std"] = dist.mean, dist.stddev
        values, log_prob, entropy = p.evaluate_actions(obs, actions)
        out.update(values=values, log_prob=log_prob, value=p.predict_values(obs))
    elif isinstance(model, DQN):
        out.update(q=model.q_net(obs), q_target=model.q_net_target(obs))
    else:
        out["critic"] = torch.cat(model.critic(obs, actions), 1)
        out["critic_target"] = torch.cat(model.critic_target(obs, actions), 1)
        if isinstance(model, SAC):
            mean, log_std, _ = model.actor.get_action_dist_params(obs)
            out.update(mean=mean, log_std=log_std, log_ent_coef=model.log_ent_coef)
        else:
            out.update(actor=model.actor(obs), actor_target=model.actor_target(obs))
    return out


def random_obs(model, rng, n):
    space = model.observation_space
    if space.dtype == np.uint8:
        return torch.as_tensor(rng.integers(0, 256, (n, *space.shape)).astype(np.float32))
    return torch.as_tensor(rng.uniform(-1, 1, (n, *space.shape)).astype(np.float32))


def random_actions(model, rng, n):
    space = model.action_space
    if isinstance(space, spaces.Discrete):
        return torch.as_tensor(rng.integers(0, space.n, n))
    return torch.as_tensor(rng.uniform(-1, 1, (n, *space.shape)).astype(np.float32))


@pytest.mark.parametrize(("algo", "kind"), CASES)
@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**16), risk=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3))
def test_outputs_identical_at_init_for_any_risk(algo, kind, seed, risk):
    model, patched = pair(algo, kind)
    rng = np.random.default_rng(seed)
    obs = random_obs(model, rng, 3)
    actions = random_actions(model, rng, 3)
    risk_t = torch.tensor(risk, dtype=torch.float32).reshape(3, 1)
    with torch.no_grad():
        ref = outputs(model, obs, actions)
        got = outputs(patched, {"obs": obs, "risk": risk_t}, actions)
    assert set(ref) == set(got)
    for key in ref:
        diff = float((ref[key] - got[key]).detach().abs().max())
        assert diff <= 1e-5, f"{algo}/{kind} {key}: max abs diff {diff}"


@pytest.mark.parametrize(("algo", "kind"), CASES)
def test_new_parameters_are_risk_and_zero_and_receive_gradients(algo, kind):
    model, patched = pair(algo, kind)
    names = ad.risk_parameters(patched.policy)
    assert names and set(patched.policy.state_dict()) - set(model.policy.state_dict()) == set(names)
    params = dict(patched.policy.named_parameters())
    assert all(float(params[n].abs().max()) == 0.0 for n in names)
    rng = np.random.default_rng(0)
    obs = {"obs": random_obs(model, rng, 4), "risk": torch.rand(4, 1)}
    actions = random_actions(model, rng, 4)
    patched.policy.zero_grad()
    loss = sum(
        v.float().pow(2).sum() for k, v in outputs(patched, obs, actions).items() if k != "action"
    )
    loss.backward()
    live = [n for n in names if "target" not in n]  # target nets are updated by polyak, not grads
    grads = [float(params[n].grad.abs().max()) if params[n].grad is not None else 0.0 for n in live]
    assert min(grads) > 0.0, dict(zip(live, grads, strict=True))


def test_loading_original_checkpoint_reports_only_risk_missing():
    model, patched = pair("SAC", "Mlp")
    result = patched.policy.load_state_dict(model.policy.state_dict(), strict=False)
    assert result.unexpected_keys == []
    assert sorted(result.missing_keys) == sorted(ad.risk_parameters(patched.policy))
    bad = dict(model.policy.state_dict())
    bad["actor.bogus"] = torch.zeros(1)
    with pytest.raises(ValueError, match="differ only by risk_"):
        ad.load_original_weights(patched.policy, bad)


def test_inject_risk_rejects_bad_input():
    with pytest.raises(TypeError, match="expected a Stable-Baselines3 model"):
        ad.inject_risk(torch.nn.Linear(2, 2))
    _, patched = pair("PPO", "Mlp")
    with pytest.raises(TypeError, match="non-Dict observation space"):
        ad.inject_risk(patched)
    with pytest.raises(NotImplementedError, match="expected use_sde=False"):
        ad.inject_risk(build("SAC", "Mlp", use_sde=True))


def test_wrapper_passes_gymnasium_and_sb3_check_env():
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    pytest.importorskip("highway_env")
    env = gym.make(
        "highway-fast-v0",
        render_mode="rgb_array",
        config={"screen_width": 64, "screen_height": 64, "vehicles_count": 5, "duration": 4},
    )
    wrapped = ad.RiskObservationWrapper(env, RiskToken(tiny_scorer(), frame_stride=1))
    obs, _ = wrapped.reset(seed=0)
    assert wrapped.observation_space.contains(obs) and obs["risk"].dtype == np.float32
    frame = ad.grab_frame(wrapped)
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.std() > 0  # not all-black
    assert env.unwrapped.enable_auto_render is False
    gym_check_env(wrapped, skip_render_check=True)
    sb3_check_env(wrapped, warn=False)


def test_wrapper_is_causal_and_resets_token():
    env = ad.RiskObservationWrapper(PixelEnv(horizon=4), mean_token())
    reference = mean_token()
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        reference.reset()
        frames = [env.unwrapped.render()]
        assert obs["risk"][0] == pytest.approx(reference.step(frames[-1]), abs=1e-7)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(0)
            done = terminated or truncated
            frames.append(env.unwrapped.render())
            assert obs["risk"][0] == pytest.approx(reference.step(frames[-1]), abs=1e-7)
    with pytest.raises(TypeError, match="expected a RiskToken"):
        ad.RiskObservationWrapper(PixelEnv(), object())


@pytest.mark.parametrize("scorer", ["mean", "tiny-xclip"])
def test_vec_wrapper_equals_per_env_tokens_across_resets(scorer):
    from stable_baselines3.common.vec_env import DummyVecEnv

    def token():
        if scorer == "mean":
            return mean_token(stride=2)
        return RiskToken(tiny_scorer(), frame_stride=1)

    horizons = [3, 5, 4]
    venv = ad.RiskVecEnvWrapper(
        DummyVecEnv([(lambda h=h: ad.FrameInfoWrapper(PixelEnv(horizon=h))) for h in horizons]),
        token(),
    )
    singles = [ad.RiskObservationWrapper(PixelEnv(horizon=h), token()) for h in horizons]
    venv.seed(7)
    obs = venv.reset()
    single_obs = [e.reset(seed=7 + i)[0] for i, e in enumerate(singles)]
    calls = venv.token.stats["forward_passes"]
    for step in range(9):
        for i in range(len(singles)):
            np.testing.assert_allclose(obs["risk"][i], single_obs[i]["risk"], atol=1e-5)
            np.testing.assert_allclose(obs["obs"][i], single_obs[i]["obs"], atol=1e-6)
        obs, _, dones, infos = venv.step(np.zeros(len(horizons), dtype=np.int64))
        for i, e in enumerate(singles):
            o, _, term, trunc, _ = e.step(0)
            if term or trunc:
                assert dones[i]
                assert set(infos[i]["terminal_observation"]) == {"obs", "risk"}
                o, _ = e.reset()
            single_obs[i] = o
        assert "vlaad_frame" not in infos[0]
        assert (
            venv.token.stats["forward_passes"] - calls <= step + 1
        )  # <= one batched call per step


@pytest.mark.parametrize("algo", list(ALGOS))
def test_learn_moves_risk_weights_and_checkpoints_round_trip(algo, tmp_path):
    kind = "Cnn" if algo in ("PPO", "SAC") else "Mlp"
    model = build(algo, kind)
    env = ad.RiskObservationWrapper(
        PixelEnv(image=kind == "Cnn", continuous=CONTINUOUS[algo]), mean_token()
    )
    patched = ad.inject_risk(model, env=env)
    names = ad.risk_parameters(patched.policy)
    before = {n: p.detach().clone() for n, p in patched.policy.named_parameters() if n in names}
    patched.learn(16)
    after = dict(patched.policy.named_parameters())
    assert max(float((after[n] - before[n]).abs().max()) for n in before) > 0.0
    ad.save_pretrained(patched, tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [
        "config.json",
        "policy.safetensors",
    ]
    loaded = ad.from_pretrained(tmp_path / "ckpt", env=env)
    ref_sd, got_sd = patched.policy.state_dict(), loaded.policy.state_dict()
    assert ref_sd.keys() == got_sd.keys()
    assert all(torch.equal(ref_sd[k], got_sd[k]) for k in ref_sd)
    obs = {k: v[None] for k, v in env.observation_space.sample().items()}
    np.testing.assert_array_equal(
        patched.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )
    with pytest.raises(TypeError, match="unknown"):
        ad.from_pretrained(tmp_path / "ckpt", not_an_arg=1)


def test_sb3_native_zip_round_trip(tmp_path):
    _, patched = pair("TD3", "Mlp")
    patched.save(tmp_path / "model.zip")
    loaded = TD3.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded.policy) is ad.RiskTD3Policy
    sd = loaded.policy.state_dict()
    assert all(torch.equal(v, sd[k]) for k, v in patched.policy.state_dict().items())


def test_patched_model_learns_on_the_batched_vec_wrapper():
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = ad.RiskVecEnvWrapper(
        DummyVecEnv([(lambda h=h: ad.FrameInfoWrapper(PixelEnv(horizon=h))) for h in (3, 4)]),
        mean_token(),
    )
    patched = ad.inject_risk(build("PPO", "Mlp"), env=venv)
    assert patched.n_envs == 2 and patched.rollout_buffer.n_envs == 2
    patched.learn(16)
    assert patched.num_timesteps >= 16


def _expert(algo):
    if CONTINUOUS[algo]:
        return lambda env: np.clip(env.unwrapped._state[:2], -1, 1).astype(np.float32)
    return lambda env: int(env.unwrapped._state[0] > 0)


@pytest.mark.parametrize(
    ("algo", "mode"), [("PPO", "bc"), ("DQN", "bc"), ("SAC", "bc"), ("TD3", "rl")]
)
def test_finetune_moves_risk_weights_and_bc_loss_falls(algo, mode):
    from vlaad_plugin.recipes.sb3.finetune import SB3FinetuneConfig, finetune

    config = SB3FinetuneConfig(mode=mode, bc_states=48, batch_size=16, rl_timesteps_per_epoch=12)
    env = PixelEnv(continuous=CONTINUOUS[algo])
    with_token = finetune(
        build(algo, "Mlp"), env, token=mean_token(), expert=_expert(algo), config=config
    )
    control = finetune(
        build(algo, "Mlp"),
        PixelEnv(continuous=CONTINUOUS[algo]),
        expert=_expert(algo),
        config=config,
    )
    assert len(with_token.epoch_seconds) == len(control.epoch_seconds) == 5
    assert with_token.risk_weight_change > 0.0 and control.risk_weight_change == 0.0
    assert list(ad.risk_parameters(control.model.policy)) == []
    assert isinstance(with_token.model.observation_space, spaces.Dict)
    if mode == "bc":
        assert with_token.epoch_losses[-1] < with_token.epoch_losses[0]
        # identical outputs at init -> the first epoch's loss matches the control's
        assert with_token.epoch_losses[0] == pytest.approx(control.epoch_losses[0], rel=1e-4)


def test_finetune_config_is_validated():
    from vlaad_plugin.recipes.sb3.finetune import SB3FinetuneConfig

    assert SB3FinetuneConfig().epochs == 5 and SB3FinetuneConfig().learning_rate == 1e-4
    with pytest.raises(ValueError, match="mode: expected one of"):
        SB3FinetuneConfig(mode="dagger")
    with pytest.raises(ValueError, match=r"epochs: expected an int >= 1, got 0"):
        SB3FinetuneConfig(epochs=0)
    with pytest.raises(ValueError, match="SB3FinetuneConfig: unknown keys"):
        SB3FinetuneConfig.from_dict({"epoch": 5})


def test_carry_vec_normalize_normalises_obs_like_the_pretrained_run():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    old = VecNormalize(DummyVecEnv([lambda: PixelEnv()]))
    old.obs_rms.mean[:] = 0.3
    old.obs_rms.var[:] = 4.0
    old.training = False
    venv = ad.RiskVecEnvWrapper(
        DummyVecEnv([lambda: ad.FrameInfoWrapper(PixelEnv())]), mean_token()
    )
    new = ad.carry_vec_normalize(old, venv)
    new.training = False
    raw = {"obs": np.ones((1, 5), np.float32), "risk": np.full((1, 1), 0.7, np.float32)}
    got = new.normalize_obs(raw)
    np.testing.assert_allclose(got["obs"], old.normalize_obs(raw["obs"]))
    np.testing.assert_allclose(got["risk"], raw["risk"])
    with pytest.raises(TypeError, match="expected the pretrained run's VecNormalize"):
        ad.carry_vec_normalize(object(), venv)
