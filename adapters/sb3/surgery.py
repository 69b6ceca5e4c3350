"""Policy surgery: `inject_risk` turns an SB3 model into one that also reads the risk token.

`inject_risk` keeps every original parameter under its original state-dict key and adds only
`risk_*` parameters: the features extractor emits `[features, risk]` and every first layer that reads
the features becomes a `SlicedRiskLinear` (`vlaad_plugin.adapters.layers`): the original
`nn.Linear` on the original columns plus a zero-initialised `risk_weight` on the risk column. At
initialisation the patched model's actions, action distributions, values, Q-values, target networks
and critics therefore equal the original's for every risk value, and gradients reach `risk_weight`
through the non-zero risk input.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import (
    DictReplayBuffer,
    DictRolloutBuffer,
    ReplayBuffer,
    RolloutBuffer,
)
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.utils import (
    check_for_correct_spaces,
    get_parameters_by_name,
    obs_as_tensor,
)
from stable_baselines3.common.vec_env import unwrap_vec_normalize
from stable_baselines3.dqn.policies import DQNPolicy
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from vlaad_plugin.adapters.layers import SlicedRiskLinear
from vlaad_plugin.adapters.sb3.wrappers import OBS_KEY, RISK_KEY, risk_observation_space

__all__ = [
    "RiskActorCriticPolicy",
    "RiskDQNPolicy",
    "RiskFeaturesExtractor",
    "RiskSACPolicy",
    "RiskTD3Policy",
    "copy_model",
    "init_discrepancy",
    "inject_risk",
    "is_risk_injected",
    "load_original_weights",
    "risk_parameters",
]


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
    if not isinstance(layer, nn.Linear) or isinstance(layer, SlicedRiskLinear):
        raise TypeError(
            f"expected an nn.Linear reading the features at {name!r}, got {type(layer).__name__}; "
            "only SB3's MLP heads are supported"
        )
    new = SlicedRiskLinear.from_linear(layer, risk_index, risk_dim)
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
    """`ActorCriticPolicy` (PPO, A2C; Mlp and Cnn) whose first feature-reading layers are `SlicedRiskLinear`."""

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
    """`SACPolicy` (Mlp and Cnn) with `SlicedRiskLinear` first layers in the actor and every critic."""

    def make_actor(self, features_extractor=None):
        _reject_sde(self.actor_kwargs.get("use_sde", False))
        actor = super().make_actor(features_extractor)
        slot = _risk_slot(actor.features_extractor)
        _patch_head(actor.latent_pi, [(actor, "mu"), (actor, "log_std")], slot)
        return actor


class RiskTD3Policy(_OffPolicyRiskMixin, TD3Policy):
    """`TD3Policy` (Mlp and Cnn) with `SlicedRiskLinear` first layers in actor, critics and targets."""

    def make_actor(self, features_extractor=None):
        actor = super().make_actor(features_extractor)
        _patch(actor.mu, "0", *_risk_slot(actor.features_extractor))
        return actor


class RiskDQNPolicy(DQNPolicy):
    """`DQNPolicy` (Mlp and Cnn) with a `SlicedRiskLinear` first layer in the online and target Q-nets."""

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


def _policy_module(policy: BaseAlgorithm | nn.Module) -> nn.Module:
    return policy.policy if isinstance(policy, BaseAlgorithm) else policy


def risk_parameters(policy: BaseAlgorithm | nn.Module) -> dict[str, nn.Parameter]:
    """The parameters `inject_risk` added, by state-dict key (every key has a `risk_*` part).

    Args:
        policy: an SB3 model (its `.policy` is read) or a policy module.
    """
    return {
        name: param
        for name, param in _policy_module(policy).named_parameters()
        if any(part.startswith("risk_") for part in name.split("."))
    }


def is_risk_injected(policy: BaseAlgorithm | nn.Module) -> bool:
    """True when `policy` (an SB3 model or policy module) was patched by `inject_risk`."""
    return any(isinstance(m, RiskFeaturesExtractor) for m in _policy_module(policy).modules())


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
    key, new zero-initialised `risk_*` parameters (see `risk_parameters`), and identical outputs
    at init for any risk. The original model is not modified. Optimiser states (Adam moments) start
    fresh, replay / rollout buffers start empty (old transitions carry no risk); SAC's learned
    entropy coefficient is carried over; counters and schedules are kept. `copy_model` does the same
    without the risk (the "w/o VLAAD" control starts from the same state).

    Args:
        model: a trained SB3 model.
        env: optional env (gym env or VecEnv) with the Dict space; set on the returned model.

    Returns:
        The patched model, trainable with `model.learn` and savable with `save_pretrained`.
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
