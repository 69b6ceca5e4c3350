"""Stable-Baselines3 adapter: a risk observation for gymnasium / VecEnv, and `inject_risk` for models.

The risk token reaches an SB3 policy as one more observation key::

    env = RiskObservationWrapper(env, token)          # obs -> {"obs": obs, "risk": (1,) float32}
    model = inject_risk(PPO.load(...), env=env)       # same algorithm, Dict observation space

`inject_risk` keeps every original parameter under its original state-dict key and adds only
`risk_*` parameters: the features extractor emits `[features, risk]` and every first layer that reads
the features becomes a `RiskLinear` — the original `nn.Linear` on the original columns plus a
zero-initialised `risk_weight` on the risk column (a split linear). At initialisation the patched
model's actions, action distributions, values, Q-values, target networks and critics therefore equal
the original's for every risk value (bitwise, up to BLAS blocking), and gradients reach `risk_weight`
through the non-zero risk input.

Checkpoints: `save_risk_model` / `load_risk_model` write and read `config.json` + `policy.safetensors`
(no pickle). SB3's own `model.save` / `ALGO.load` also work on a patched model (the policy and
extractor classes are importable module-level classes), but that zip holds pickled parts; use it only
for interop with SB3 tooling and only load zips you wrote yourself.
"""

from __future__ import annotations

import copy
import inspect
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import (
    DictReplayBuffer,
    DictRolloutBuffer,
    ReplayBuffer,
    RolloutBuffer,
)
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.dqn.policies import DQNPolicy
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from vlaad_plugin._io import atomic_write_bytes

__all__ = [
    "OBS_KEY",
    "RISK_KEY",
    "FrameInfoWrapper",
    "RiskActorCriticPolicy",
    "RiskDQNPolicy",
    "RiskFeaturesExtractor",
    "RiskLinear",
    "RiskObservationWrapper",
    "RiskSACPolicy",
    "RiskTD3Policy",
    "RiskVecEnvWrapper",
    "grab_frame",
    "init_discrepancy",
    "carry_vec_normalize",
    "copy_model",
    "inject_risk",
    "load_original_weights",
    "make_risk_vec_env",
    "load_risk_model",
    "risk_observation_space",
    "risk_parameter_names",
    "save_risk_model",
]

OBS_KEY = "obs"
RISK_KEY = "risk"
FRAME_KEY = "vlaad_frame"


def risk_observation_space(observation_space: spaces.Space) -> spaces.Dict:
    """`Dict(obs=<observation_space>, risk=Box(0, 1, (1,), float32))`."""
    if isinstance(observation_space, spaces.Dict):
        raise TypeError(
            "expected a non-Dict observation space to wrap, got a Dict; nested Dict spaces are not "
            "supported by SB3 (wrap the env before any Dict-producing wrapper)"
        )
    return spaces.Dict(
        {OBS_KEY: observation_space, RISK_KEY: spaces.Box(0.0, 1.0, (1,), dtype=np.float32)}
    )


# --------------------------------------------------------------------------------- frames
def grab_frame(env: gym.Env) -> np.ndarray:
    """One `(H, W, 3)` uint8 RGB frame of `env`'s current state.

    highway-env: `vlaad_plugin.sim.render_frame` when available, else `env.render()` with the
    viewer's auto-render flag switched back off (left on, every later `step` redraws each
    simulation sub-step and throws the frames away). Other envs: `env.render()` (rgb_array mode).
    """
    base = env.unwrapped
    if hasattr(base, "enable_auto_render"):  # highway-env AbstractEnv
        try:
            from vlaad_plugin.sim.env import render_frame
        except ImportError:  # the sim package is optional for plain highway-env envs
            render_frame = None
        if render_frame is not None:
            return np.asarray(render_frame(env))
        frame = base.render()
        base.enable_auto_render = False
    else:
        frame = env.render()
    if frame is None:
        raise ValueError(
            "expected env.render() to return an (H, W, 3) uint8 frame, got None; create the env "
            "with render_mode='rgb_array' or pass frame_fn="
        )
    return np.asarray(frame)


class RiskObservationWrapper(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Adds the collision-risk token to every observation: `{"obs": obs, "risk": (1,) float32}`.

    The token is stepped once per env step (and once at reset, after `token.reset()`), on the frame of
    the state the observation describes, so the risk at step t uses frames up to t only. The token
    belongs to this wrapper (one stream): do not share it between envs; for a `VecEnv` use
    `RiskVecEnvWrapper`, which scores all envs in one batched call.

    Args:
        env: the env to wrap (non-Dict observation space).
        token: a `vlaad_plugin.RiskToken` (its `frame_stride` counts env steps).
        frame_fn: `env -> (H, W, 3) uint8`; default `grab_frame`.
    """

    def __init__(
        self, env: gym.Env, token: Any, frame_fn: Callable[[gym.Env], np.ndarray] | None = None
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, token=token, frame_fn=frame_fn)
        gym.ObservationWrapper.__init__(self, env)
        if not (hasattr(token, "step") and hasattr(token, "reset")):
            raise TypeError(
                f"expected a RiskToken (with step/reset), got {type(token).__name__}; build one with "
                "RiskToken(VLAADScorer(...)) or RiskToken.from_pretrained(dir)"
            )
        self.token = token
        self.frame_fn = frame_fn or grab_frame
        self.observation_space = risk_observation_space(env.observation_space)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.token.reset()
        return super().reset(seed=seed, options=options)

    def observation(self, observation: Any) -> dict[str, Any]:
        needs = self.token.num_streams is None or bool(np.any(self.token.needs_frame))
        frame = self.frame_fn(self.env) if needs else None
        prob = float(self.token.step(frame))
        return {OBS_KEY: observation, RISK_KEY: np.array([prob], dtype=np.float32)}


class FrameInfoWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Puts the rendered frame of the current state into `info[key]` at reset and at every step.

    Lets `RiskVecEnvWrapper` get every env's frame through the VecEnv's own infos (and
    `reset_infos` after an automatic reset), also from subprocess workers.
    """

    def __init__(
        self,
        env: gym.Env,
        frame_fn: Callable[[gym.Env], np.ndarray] | None = None,
        key: str = FRAME_KEY,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, frame_fn=frame_fn, key=key)
        gym.Wrapper.__init__(self, env)
        self.frame_fn = frame_fn or grab_frame
        self.key = key

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, {**info, self.key: self.frame_fn(self.env)}

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, self.key: self.frame_fn(self.env)}


class RiskVecEnvWrapper(VecEnvWrapper):
    """The VecEnv form of `RiskObservationWrapper`: one token stream per env, ONE batched
    `token.step(frames)` call per vector step, and per-env stream resets when an episode ends.

    Each sub-env must be wrapped in `FrameInfoWrapper` (frames travel in the infos, so this works
    with `SubprocVecEnv` too). After an automatic reset, the new episode's first observation gets the
    risk of its first frame (the stream is reset first); the `terminal_observation` in that env's
    info gets the stream's last risk before the reset (frames up to t-1): still causal, and it keeps
    the forward at one batched call per step.

    Args:
        venv: the VecEnv (non-Dict observation space).
        token: a `vlaad_plugin.RiskToken`, used for `venv.num_envs` streams.
        key: the info key `FrameInfoWrapper` writes.
    """

    def __init__(self, venv: VecEnv, token: Any, key: str = FRAME_KEY) -> None:
        super().__init__(venv, observation_space=risk_observation_space(venv.observation_space))
        self.token = token
        self.key = key

    def _frames(self, infos: list[dict[str, Any]]) -> np.ndarray:
        frames = []
        for i, info in enumerate(infos):
            if self.key not in info:
                raise KeyError(
                    f"expected info[{self.key!r}] with env {i}'s frame, got keys {sorted(info)}; wrap "
                    "each sub-env in FrameInfoWrapper (see make_risk_vec_env)"
                )
            frames.append(np.asarray(info.pop(self.key)))
        return np.stack(frames)  # (N, H, W, 3)

    def _risk(self, frames: np.ndarray) -> np.ndarray:
        probs = np.asarray(self.token.step(frames), dtype=np.float32)  # (N,)
        return probs.reshape(-1, 1)

    def reset(self):
        obs = self.venv.reset()
        self.reset_infos = self.venv.reset_infos
        self.token.reset()
        risk = self._risk(self._frames(self.reset_infos))
        return {OBS_KEY: obs, RISK_KEY: risk}

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.reset_infos = self.venv.reset_infos
        done_idx = np.flatnonzero(dones)
        previous = np.asarray(self.token.probability, dtype=np.float32).reshape(-1, 1)
        frame_infos = [
            self.reset_infos[i] if dones[i] else infos[i] for i in range(self.venv.num_envs)
        ]
        for i in done_idx:
            infos[i].pop(self.key, None)  # the terminal frame is not used (see class docstring)
        if done_idx.size:
            self.token.reset(streams=done_idx.tolist())
        risk = self._risk(self._frames(frame_infos))
        for i in done_idx:
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:
                infos[i]["terminal_observation"] = {OBS_KEY: terminal, RISK_KEY: previous[i].copy()}
        return {OBS_KEY: obs, RISK_KEY: risk}, rewards, dones, infos


def make_risk_vec_env(
    env_fns: list[Callable[[], gym.Env]],
    token: Any,
    frame_fn: Callable[[gym.Env], np.ndarray] | None = None,
    vec_env_cls: type[VecEnv] | None = None,
) -> RiskVecEnvWrapper:
    """`RiskVecEnvWrapper(vec_env_cls([FrameInfoWrapper(Monitor(fn())) ...]), token)`."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def wrap(fn: Callable[[], gym.Env]) -> Callable[[], gym.Env]:
        return lambda: FrameInfoWrapper(Monitor(fn()), frame_fn=frame_fn)

    venv = (vec_env_cls or DummyVecEnv)([wrap(fn) for fn in env_fns])
    return RiskVecEnvWrapper(venv, token)


def carry_vec_normalize(old: Any, venv: VecEnv) -> Any:
    """Wrap a risk-Dict `venv` in `VecNormalize` that normalises only the "obs" key with the
    pretrained model's statistics (copied from `old`, a `VecNormalize`); the risk stays raw.

    A model pretrained under VecNormalize must see identically normalised observations after
    `inject_risk`, or the exact-at-init guarantee does not hold in the env.
    """
    from stable_baselines3.common.vec_env import VecNormalize

    if not isinstance(old, VecNormalize):
        raise TypeError(f"expected the pretrained run's VecNormalize, got {type(old).__name__}")
    new = VecNormalize(
        venv,
        training=old.training,
        norm_obs=old.norm_obs,
        norm_reward=old.norm_reward,
        clip_obs=old.clip_obs,
        clip_reward=old.clip_reward,
        gamma=old.gamma,
        epsilon=old.epsilon,
        norm_obs_keys=[OBS_KEY],
    )
    if old.norm_obs:
        new.obs_rms = {OBS_KEY: copy.deepcopy(old.obs_rms)}
    new.ret_rms = copy.deepcopy(old.ret_rms)
    return new


# --------------------------------------------------------------------------------- layers
class RiskLinear(nn.Linear):
    """A split linear: `base(x without the risk columns) + risk_weight @ risk`.

    `weight`/`bias` keep the original layer's shapes and state-dict keys; `risk_weight` (out,
    risk_dim) is new and starts at zero, so the output equals the original layer's exactly.

    Args:
        in_features: input width without the risk columns.
        out_features: output width.
        risk_index: position of the first risk column in the (wider) input.
        risk_dim: number of risk columns.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        risk_index: int,
        risk_dim: int = 1,
        bias: bool = True,
    ) -> None:
        super().__init__(in_features, out_features, bias=bias)
        if not 0 <= risk_index <= in_features:
            raise ValueError(f"risk_index must be in [0, {in_features}], got {risk_index}")
        self.risk_index = int(risk_index)
        self.risk_dim = int(risk_dim)
        self.risk_weight = nn.Parameter(torch.zeros(out_features, risk_dim))

    @classmethod
    def from_linear(cls, linear: nn.Linear, risk_index: int, risk_dim: int = 1) -> RiskLinear:
        """Wrap a layer built for the wider input: its risk columns are dropped, the rest kept."""
        width = linear.in_features - risk_dim
        layer = cls(width, linear.out_features, risk_index, risk_dim, bias=linear.bias is not None)
        layer = layer.to(device=linear.weight.device, dtype=linear.weight.dtype)
        keep = [c for c in range(linear.in_features) if not risk_index <= c < risk_index + risk_dim]
        with torch.no_grad():
            layer.weight.copy_(linear.weight[:, keep])
            if linear.bias is not None:
                layer.bias.copy_(linear.bias)
        return layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, in + risk_dim) -> (B, out)
        i, r = self.risk_index, self.risk_dim
        risk = x[..., i : i + r]  # (B, r)
        if i + r == x.shape[-1]:
            rest = x[..., :i].contiguous()  # (B, in)
        else:
            rest = torch.cat([x[..., :i], x[..., i + r :]], dim=-1)  # (B, in)
        return F.linear(rest, self.weight, self.bias) + F.linear(risk, self.risk_weight)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, risk_index={self.risk_index}, risk_dim={self.risk_dim}"


class RiskFeaturesExtractor(BaseFeaturesExtractor):
    """Features `[base(obs["obs"]), obs["risk"]]` for a `Dict(obs, risk)` space.

    The base extractor (e.g. `FlattenExtractor`, `NatureCNN`) is built on the "obs" subspace and its
    submodules are registered here under their own names, so state-dict keys equal those of the
    unpatched policy (`features_extractor.cnn.0.weight`, ...): a checkpoint of the original loads
    with only the `risk_*` keys missing.

    Args:
        observation_space: `Dict(obs=..., risk=Box(0, 1, (R,)))`.
        base_class: the original features extractor class.
        base_kwargs: its keyword arguments.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        base_class: type[BaseFeaturesExtractor] | None = None,
        base_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(observation_space, spaces.Dict) or set(observation_space.spaces) != {
            OBS_KEY,
            RISK_KEY,
        }:
            raise TypeError(
                f"expected Dict({OBS_KEY}=..., {RISK_KEY}=Box(0, 1, (1,))), got {observation_space}; "
                "wrap the env with RiskObservationWrapper"
            )
        if base_class is None:
            from stable_baselines3.common.torch_layers import FlattenExtractor

            base_class = FlattenExtractor
        base = base_class(observation_space[OBS_KEY], **(base_kwargs or {}))
        self.risk_dim = int(np.prod(observation_space[RISK_KEY].shape))
        super().__init__(observation_space, base.features_dim + self.risk_dim)
        self.risk_index = base.features_dim
        for name, module in base.named_children():
            self.add_module(name, module)
        for name, param in base.named_parameters(recurse=False):
            self.register_parameter(name, param)
        for name, buf in base.named_buffers(recurse=False):
            self.register_buffer(name, buf)
        self.__dict__["_base"] = base  # not a registered child: its modules are ours already

    def train(self, mode: bool = True) -> RiskFeaturesExtractor:
        super().train(mode)
        self._base.training = mode
        return self

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        features = self._base(observations[OBS_KEY])  # (B, F)
        risk = observations[RISK_KEY].reshape(features.shape[0], -1).to(features.dtype)  # (B, R)
        return torch.cat([features, risk], dim=1)  # (B, F + R)


def _patch(owner: nn.Module, name: str, risk_index: int, risk_dim: int) -> None:
    layer = owner[int(name)] if isinstance(owner, nn.Sequential) else getattr(owner, name)
    if not isinstance(layer, nn.Linear) or isinstance(layer, RiskLinear):
        raise TypeError(
            f"expected an nn.Linear reading the features at {name!r}, got {type(layer).__name__}; "
            "only SB3's MLP heads are supported"
        )
    new = RiskLinear.from_linear(layer, risk_index, risk_dim)
    if isinstance(owner, nn.Sequential):
        owner[int(name)] = new
    else:
        setattr(owner, name, new)


def _risk_slot(extractor: nn.Module) -> tuple[int, int]:
    if not isinstance(extractor, RiskFeaturesExtractor):
        raise TypeError(
            f"expected features_extractor_class=RiskFeaturesExtractor, got {type(extractor).__name__}"
        )
    return extractor.risk_index, extractor.risk_dim


def _patch_head(net: nn.Sequential, fallbacks: list[tuple[nn.Module, str]], slot: tuple[int, int]):
    """Patch the first layer of `net`, or (empty net: features read directly) the fallback layers."""
    if len(net) > 0:
        _patch(net, "0", *slot)
    else:
        for owner, name in fallbacks:
            _patch(owner, name, *slot)


def _reject_sde(use_sde: bool) -> None:
    if use_sde:
        raise NotImplementedError(
            "expected use_sde=False: gSDE's exploration noise reads the latent features, so it "
            "would not be an exact no-op at init"
        )


class RiskActorCriticPolicy(ActorCriticPolicy):
    """`ActorCriticPolicy` (PPO, A2C; Mlp and Cnn) whose first feature-reading layers are `RiskLinear`."""

    def _build(self, lr_schedule) -> None:
        _reject_sde(self.use_sde)
        super()._build(lr_schedule)
        extractor = (
            self.features_extractor if self.share_features_extractor else self.pi_features_extractor
        )
        slot = _risk_slot(extractor)
        _patch_head(self.mlp_extractor.policy_net, [(self, "action_net")], slot)
        _patch_head(self.mlp_extractor.value_net, [(self, "value_net")], slot)
        self.optimizer = self.optimizer_class(
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )


class _OffPolicyRiskMixin:
    def make_critic(self, features_extractor=None):
        critic = super().make_critic(features_extractor)
        slot = _risk_slot(critic.features_extractor)
        for (
            q_net
        ) in critic.q_networks:  # input [features, risk, action]: risk inserted, not appended
            _patch(q_net, "0", *slot)
        return critic


class RiskSACPolicy(_OffPolicyRiskMixin, SACPolicy):
    """`SACPolicy` (Mlp and Cnn) with `RiskLinear` first layers in the actor and every critic."""

    def make_actor(self, features_extractor=None):
        _reject_sde(self.actor_kwargs.get("use_sde", False))
        actor = super().make_actor(features_extractor)
        slot = _risk_slot(actor.features_extractor)
        _patch_head(actor.latent_pi, [(actor, "mu"), (actor, "log_std")], slot)
        return actor


class RiskTD3Policy(_OffPolicyRiskMixin, TD3Policy):
    """`TD3Policy` (Mlp and Cnn) with `RiskLinear` first layers in actor, critics and targets."""

    def make_actor(self, features_extractor=None):
        actor = super().make_actor(features_extractor)
        _patch(actor.mu, "0", *_risk_slot(actor.features_extractor))
        return actor


class RiskDQNPolicy(DQNPolicy):
    """`DQNPolicy` (Mlp and Cnn) with a `RiskLinear` first layer in the online and target Q-nets."""

    def make_q_net(self):
        q_net = super().make_q_net()
        _patch(q_net.q_net, "0", *_risk_slot(q_net.features_extractor))
        return q_net


def _risk_policy_class(policy: BasePolicy) -> type[BasePolicy]:
    for base, risk_cls in (
        (SACPolicy, RiskSACPolicy),
        (TD3Policy, RiskTD3Policy),
        (DQNPolicy, RiskDQNPolicy),
        (ActorCriticPolicy, RiskActorCriticPolicy),
    ):
        if isinstance(policy, base):
            return risk_cls
    raise TypeError(
        f"expected a PPO, A2C, SAC, TD3 or DQN policy, got {type(policy).__name__}; other "
        "algorithms are not supported"
    )


def risk_parameter_names(module: nn.Module) -> list[str]:
    """State-dict keys of the parameters `inject_risk` added (every path has a `risk_*` part)."""
    return [
        name
        for name, _ in module.named_parameters()
        if any(part.startswith("risk_") for part in name.split("."))
    ]


# --------------------------------------------------------------------------------- the model
def _policy_kwargs(policy: BasePolicy) -> dict[str, Any]:
    """Constructor kwargs (besides spaces, lr_schedule, use_sde) of the policy's risk version."""
    params = dict(policy._get_constructor_parameters())
    for key in ("observation_space", "action_space", "lr_schedule", "use_sde"):
        params.pop(key, None)
    if hasattr(policy, "share_features_extractor"):  # not in SB3's constructor parameters
        params["share_features_extractor"] = policy.share_features_extractor
    # squash_output/full_std/use_expln are None without gSDE; ActorCriticPolicy wants bools.
    for key, default in (("squash_output", False), ("full_std", True), ("use_expln", False)):
        if key in params and params[key] is None:
            params[key] = default
    base_class = params.pop("features_extractor_class")
    base_kwargs = dict(params.pop("features_extractor_kwargs") or {})
    if base_class is RiskFeaturesExtractor:
        raise ValueError("expected an unpatched model, got one inject_risk already patched")
    params["features_extractor_class"] = RiskFeaturesExtractor
    params["features_extractor_kwargs"] = {"base_class": base_class, "base_kwargs": base_kwargs}
    return params


def _build_risk_policy(
    model: BaseAlgorithm, risk_space: spaces.Dict
) -> tuple[BasePolicy, dict[str, Any]]:
    policy = model.policy
    cls = _risk_policy_class(policy)
    _reject_sde(bool(getattr(model, "use_sde", False)))
    kwargs = _policy_kwargs(policy)  # what model.policy_kwargs must hold (on-policy: no use_sde)
    extra = {"use_sde": policy.use_sde} if isinstance(policy, ActorCriticPolicy) else {}
    built = cls(risk_space, model.action_space, model.lr_schedule, **kwargs, **extra)
    return built.to(model.device), kwargs


def load_original_weights(patched: nn.Module, state_dict: dict[str, torch.Tensor]) -> None:
    """Load an unpatched policy's state dict: only `risk_*` keys may be missing, none unexpected."""
    result = patched.load_state_dict(state_dict, strict=False)
    wrong_missing = [
        k for k in result.missing_keys if not any(p.startswith("risk_") for p in k.split("."))
    ]
    if wrong_missing or result.unexpected_keys:
        raise ValueError(
            "expected the original policy's checkpoint to differ only by risk_* keys, got missing "
            f"{wrong_missing} and unexpected {list(result.unexpected_keys)}"
        )


def inject_risk(model: BaseAlgorithm, env: Any = None) -> BaseAlgorithm:
    """A copy of `model` (PPO, A2C, SAC, TD3, DQN; Mlp or Cnn policy) that also reads the risk token.

    The returned model has observation space `Dict(obs=<model's space>, risk=Box(0, 1, (1,)))` (use
    `RiskObservationWrapper` / `RiskVecEnvWrapper`), every original weight copied under its original
    key, new zero-initialised `risk_*` parameters (see `risk_parameter_names`), and identical outputs
    at init for any risk. The original model is not modified. Optimiser states (Adam moments) start
    fresh, replay / rollout buffers start empty (old transitions carry no risk); SAC's learned
    entropy coefficient is carried over; counters and schedules are kept. `copy_model` does the same
    without the risk (the "w/o VLAAD" control starts from the same state).

    Args:
        model: a trained SB3 model.
        env: optional env (gym env or VecEnv) with the Dict space; set on the returned model.

    Returns:
        The patched model, trainable with `model.learn` and savable with `save_risk_model`.
    """
    return _rebuild(model, env, risk=True)


def copy_model(model: BaseAlgorithm, env: Any = None) -> BaseAlgorithm:
    """`inject_risk`'s control-arm twin: the same fresh copy (new optimiser states, empty buffers,
    env attached) of the unpatched model."""
    return _rebuild(model, env, risk=False)


def _rebuild(model: BaseAlgorithm, env: Any, risk: bool) -> BaseAlgorithm:
    if not isinstance(model, BaseAlgorithm):
        raise TypeError(
            f"expected a Stable-Baselines3 model (PPO, A2C, SAC, TD3, DQN), got {type(model).__name__}"
        )
    if risk:
        obs_space = risk_observation_space(model.observation_space)
        policy, kwargs = _build_risk_policy(model, obs_space)
        load_original_weights(policy, model.policy.state_dict())
    else:
        obs_space = model.observation_space
        params = dict(model.policy._get_constructor_parameters())
        for key in ("observation_space", "action_space", "lr_schedule"):
            params.pop(key)
        if hasattr(model.policy, "share_features_extractor"):
            params["share_features_extractor"] = model.policy.share_features_extractor
        for key, default in (("squash_output", False), ("full_std", True), ("use_expln", False)):
            if key in params and params[key] is None:
                params[key] = default
        policy = type(model.policy)(obs_space, model.action_space, model.lr_schedule, **params)
        policy = policy.to(model.device)
        policy.load_state_dict(model.policy.state_dict(), strict=True)
        kwargs = dict(params)
        if isinstance(model.policy, ActorCriticPolicy):  # on-policy algorithms pass use_sde apart
            kwargs.pop("use_sde", None)
    policy.set_training_mode(model.policy.training)

    new = copy.copy(model)
    new.__dict__ = dict(model.__dict__)
    new.observation_space = obs_space
    new.policy_class = type(policy)
    new.policy = policy
    new.policy_kwargs = kwargs
    new.env = None
    new._vec_normalize_env = None
    new._last_obs = None
    new._last_original_obs = None
    new.ep_info_buffer = None
    new.ep_success_buffer = None
    if env is not None:
        from stable_baselines3.common.utils import check_for_correct_spaces
        from stable_baselines3.common.vec_env import unwrap_vec_normalize

        venv = new._wrap_env(env, new.verbose)
        check_for_correct_spaces(venv, new.observation_space, new.action_space)
        new.env, new.n_envs = venv, venv.num_envs
        new._vec_normalize_env = unwrap_vec_normalize(venv)
    _rebuild_buffers(new, to_dict=risk)
    if hasattr(new, "_create_aliases"):
        new._create_aliases()
    _rebuild_algorithm_state(new, model)
    return new


def _rebuild_buffers(model: BaseAlgorithm, to_dict: bool) -> None:
    if hasattr(model, "rollout_buffer"):
        if to_dict and model.rollout_buffer_class in (None, RolloutBuffer):
            model.rollout_buffer_class = DictRolloutBuffer
        model.rollout_buffer = model.rollout_buffer_class(
            model.n_steps,
            model.observation_space,
            model.action_space,
            device=model.device,
            gamma=model.gamma,
            gae_lambda=model.gae_lambda,
            n_envs=model.n_envs,
            **model.rollout_buffer_kwargs,
        )
    if hasattr(model, "replay_buffer"):
        if to_dict and getattr(model, "n_steps", 1) > 1:
            raise NotImplementedError(
                "expected n_steps=1: SB3 has no n-step returns for Dict observations"
            )
        if to_dict and model.replay_buffer_class in (None, ReplayBuffer):
            model.replay_buffer_class = DictReplayBuffer
        model.replay_buffer = model.replay_buffer_class(
            model.buffer_size,
            model.observation_space,
            model.action_space,
            device=model.device,
            n_envs=model.n_envs,
            optimize_memory_usage=model.optimize_memory_usage,
            **model.replay_buffer_kwargs,
        )


def _rebuild_algorithm_state(new: BaseAlgorithm, old: BaseAlgorithm) -> None:
    from stable_baselines3.common.utils import get_parameters_by_name

    if hasattr(old, "log_ent_coef") and getattr(old, "ent_coef_optimizer", None) is not None:
        new.log_ent_coef = old.log_ent_coef.detach().clone().requires_grad_(True)
        new.ent_coef_optimizer = torch.optim.Adam([new.log_ent_coef], lr=new.lr_schedule(1))
    for stats, net in (
        ("batch_norm_stats", "critic" if hasattr(new, "critic") else "q_net"),
        ("batch_norm_stats_target", "critic_target" if hasattr(new, "critic") else "q_net_target"),
        ("actor_batch_norm_stats", "actor"),
        ("critic_batch_norm_stats", "critic"),
        ("actor_batch_norm_stats_target", "actor_target"),
        ("critic_batch_norm_stats_target", "critic_target"),
    ):
        if hasattr(old, stats):
            setattr(new, stats, get_parameters_by_name(getattr(new, net), ["running_"]))


def _outputs(model: BaseAlgorithm, obs: Any, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    policy = model.policy
    out = {"action": policy._predict(obs, deterministic=True).float()}
    if isinstance(policy, ActorCriticPolicy):
        dist = policy.get_distribution(obs).distribution
        if isinstance(dist, torch.distributions.Categorical):
            out["logits"] = dist.logits
        elif hasattr(dist, "mean"):
            out["mean"], out["std"] = dist.mean, dist.stddev
        values, log_prob, _ = policy.evaluate_actions(obs, actions)
        out.update(values=values, log_prob=log_prob)
    elif isinstance(policy, DQNPolicy):
        out.update(q=policy.q_net(obs), q_target=policy.q_net_target(obs))
    else:
        out["critic"] = torch.cat(policy.critic(obs, actions), 1)
        out["critic_target"] = torch.cat(policy.critic_target(obs, actions), 1)
        if isinstance(policy, SACPolicy):
            mean, log_std, _ = policy.actor.get_action_dist_params(obs)
            out.update(mean=mean, log_std=log_std)
        else:
            out.update(actor=policy.actor(obs), actor_target=policy.actor_target(obs))
    return out


def init_discrepancy(
    original: BaseAlgorithm, patched: BaseAlgorithm, n_states: int = 256, seed: int = 0
) -> dict[str, float]:
    """Max |patched - original| per output (actions, distributions, values, Q-values, critics,
    targets) on `n_states` states sampled from the original observation space, each with a random
    risk in [0, 1]; in eval mode. Should be <= 1e-5 everywhere right after `inject_risk`."""
    from stable_baselines3.common.utils import obs_as_tensor

    original.observation_space.seed(seed)
    original.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    raw = np.stack([original.observation_space.sample() for _ in range(n_states)])
    acts = np.stack([original.action_space.sample() for _ in range(n_states)])
    obs = obs_as_tensor(raw, original.device)
    risk = torch.as_tensor(
        rng.uniform(0, 1, (n_states, 1)).astype(np.float32), device=original.device
    )
    actions = torch.as_tensor(acts, device=original.device)
    modes = (original.policy.training, patched.policy.training)
    original.policy.set_training_mode(False)
    patched.policy.set_training_mode(False)
    try:
        with torch.no_grad():
            ref = _outputs(original, obs, actions)
            got = _outputs(patched, {OBS_KEY: obs, RISK_KEY: risk}, actions)
    finally:
        original.policy.set_training_mode(modes[0])
        patched.policy.set_training_mode(modes[1])
    return {k: float((ref[k].float() - got[k].float()).abs().max()) for k in ref}


# --------------------------------------------------------------------------------- checkpoints
_ALGORITHMS = ("PPO", "A2C", "SAC", "TD3", "DQN")


def _class_name(obj: type) -> str:
    return f"{obj.__module__}:{obj.__qualname__}"


def _resolve(name: str) -> type:
    module, _, qualname = name.partition(":")
    allowed = ("torch.", "stable_baselines3.", "vlaad_plugin.")
    if not module.startswith(allowed):
        raise ValueError(f"expected a class from {allowed}, got {name!r} (refusing to import it)")
    import importlib

    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _to_json(value: Any) -> Any:
    if isinstance(value, type):
        return {"__class__": _class_name(value)}
    if isinstance(value, dict):
        return {str(k): _to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_json(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"cannot store {type(value).__name__} {value!r} in config.json")


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__class__"}:
            return _resolve(value["__class__"])
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


def _space_to_json(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: _space_to_json(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "low": space.low.tolist(),
            "high": space.high.tolist(),
            "shape": list(space.shape),
            "dtype": str(space.dtype),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist()}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    raise TypeError(f"cannot store a {type(space).__name__} space in config.json")


def _space_from_json(data: dict[str, Any]) -> spaces.Space:
    kind = data["type"]
    if kind == "Dict":
        return spaces.Dict({k: _space_from_json(v) for k, v in data["spaces"].items()})
    if kind == "Box":
        dtype = np.dtype(data["dtype"])
        return spaces.Box(
            np.asarray(data["low"], dtype=dtype), np.asarray(data["high"], dtype=dtype), dtype=dtype
        )
    if kind == "Discrete":
        return spaces.Discrete(data["n"], start=data["start"])
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(data["nvec"])
    if kind == "MultiBinary":
        return spaces.MultiBinary(data["n"])
    raise ValueError(
        f"expected a space type in Dict/Box/Discrete/MultiDiscrete/MultiBinary, got {kind!r}"
    )


_SKIP_HPARAMS = {
    "policy",
    "env",
    "policy_kwargs",
    "device",
    "verbose",
    "tensorboard_log",
    "_init_setup_model",
    "replay_buffer_class",
    "replay_buffer_kwargs",
    "rollout_buffer_class",
    "rollout_buffer_kwargs",
    "action_noise",
    "stats_window_size",
    "supported_action_spaces",
}


def _hyperparameters(model: BaseAlgorithm) -> dict[str, Any]:
    """The algorithm's constructor arguments that are plain values (schedules: their start value)."""
    out: dict[str, Any] = {}
    for name in inspect.signature(type(model).__init__).parameters:
        if name in _SKIP_HPARAMS or name == "self" or not hasattr(model, name):
            continue
        value = getattr(model, name)
        if callable(value) and not isinstance(value, type):
            value = float(value(1.0))
        if hasattr(value, "frequency") and hasattr(value, "unit"):  # TrainFreq
            value = [int(value.frequency), value.unit.value]
        try:
            out[name] = _to_json(value)
        except TypeError:
            continue
    return out


def save_risk_model(model: BaseAlgorithm, directory: str | Path) -> Path:
    """Write a patched model as `config.json` + `policy.safetensors` (no pickle) and return the dir.

    Stored: algorithm, spaces, policy constructor arguments, plain hyperparameters (schedules as
    their start value), the policy weights (and SAC's `log_ent_coef`). Not stored: optimiser
    states, buffers, the env.
    """
    from safetensors.torch import save as st_save

    name = type(model).__name__
    if name not in _ALGORITHMS:
        raise TypeError(f"expected one of {_ALGORITHMS}, got {name}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}  # shared weights (e.g. pi/vf features extractors) are stored once
    seen: dict[tuple[int, tuple[int, ...]], str] = {}
    for key, value in model.policy.state_dict().items():
        ident = (value.untyped_storage().data_ptr() + value.storage_offset(), tuple(value.shape))
        if ident in seen:
            aliases[key] = seen[ident]
            continue
        seen[ident] = key
        tensors[key] = value.detach().cpu().contiguous()
    if getattr(model, "log_ent_coef", None) is not None:
        tensors["__algo__.log_ent_coef"] = model.log_ent_coef.detach().cpu().reshape(1)
    config = {
        "format": "vlaad-sb3-risk/1",
        "algorithm": name,
        "policy_class": _class_name(type(model.policy)),
        "observation_space": _space_to_json(model.observation_space),
        "action_space": _space_to_json(model.action_space),
        "policy_kwargs": _to_json(model.policy_kwargs),
        "hyperparameters": _hyperparameters(model),
        "num_timesteps": int(model.num_timesteps),
        "aliases": aliases,
    }
    atomic_write_bytes(directory / "policy.safetensors", st_save(tensors))
    atomic_write_bytes(directory / "config.json", json.dumps(config, indent=2).encode())
    return directory


def load_risk_model(
    directory: str | Path, env: Any = None, device: str = "cpu", **overrides: Any
) -> BaseAlgorithm:
    """Rebuild a model written by `save_risk_model`, strictly (every key must match).

    Args:
        directory: the checkpoint directory.
        env: optional env with the Dict space to attach.
        device: torch device.
        **overrides: algorithm constructor arguments replacing the stored ones (e.g.
            `learning_rate=1e-4`); unknown names raise.
    """
    import stable_baselines3
    from safetensors.torch import load_file

    directory = Path(directory)
    config = json.loads((directory / "config.json").read_text())
    if config.get("format") != "vlaad-sb3-risk/1":
        raise ValueError(f"expected format 'vlaad-sb3-risk/1', got {config.get('format')!r}")
    if config["algorithm"] not in _ALGORITHMS:
        raise ValueError(f"expected an algorithm in {_ALGORITHMS}, got {config['algorithm']!r}")
    cls = getattr(stable_baselines3, config["algorithm"])
    accepted = set(inspect.signature(cls.__init__).parameters)
    unknown = sorted(set(overrides) - accepted)
    if unknown:
        raise TypeError(
            f"unknown {cls.__name__} arguments {unknown}; accepted: {sorted(accepted - {'self'})}"
        )
    hparams = {**_from_json(config["hyperparameters"]), **overrides}
    if isinstance(hparams.get("train_freq"), list):
        hparams["train_freq"] = tuple(hparams["train_freq"])
    policy_class = _resolve(config["policy_class"])
    model = cls(policy_class, env=None, device=device, _init_setup_model=False, **hparams)
    model.observation_space = _space_from_json(config["observation_space"])
    model.action_space = _space_from_json(config["action_space"])
    model.policy_kwargs = _from_json(config["policy_kwargs"])
    model.n_envs = 1
    if env is not None:
        venv = model._wrap_env(env, model.verbose)
        model.n_envs = venv.num_envs
    model._setup_model()
    tensors = load_file(str(directory / "policy.safetensors"), device=str(model.device))
    log_ent = tensors.pop("__algo__.log_ent_coef", None)
    for key, source in config.get("aliases", {}).items():
        tensors[key] = tensors[source]
    model.policy.load_state_dict(tensors, strict=True)
    if log_ent is not None and getattr(model, "log_ent_coef", None) is not None:
        with torch.no_grad():
            model.log_ent_coef.copy_(log_ent.reshape(model.log_ent_coef.shape))
    model.num_timesteps = int(config.get("num_timesteps", 0))
    if env is not None:
        model.set_env(venv)
    return model
