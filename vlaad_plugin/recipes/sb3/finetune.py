"""Five-epoch fine-tuning of Stable-Baselines3 models, with or without the risk token.

The paper's recipe (appendix "Downstream Integration"): start from the pretrained policy, fine-tune
5 epochs at lr 1e-4, everything else unchanged. For SB3 models two modes:

- ``"bc"``: behaviour cloning from expert-relabelled states. States are visited by a mixture of the
  current policy and the expert (DAgger-style, ``beta`` = probability the expert drives) and every
  state is labelled with the expert's action; an epoch is one pass over that dataset. Loss per
  algorithm: PPO/A2C negative log-likelihood of the expert action; SAC squashed-Gaussian
  likelihood; TD3 mean squared error of the (scaled) action; DQN the DQfD large-margin loss (keeps
  Q-values meaningful). Target networks are synced afterwards.
- ``"rl"``: ``model.learn`` from the pretrained model at a constant lr, ``epochs`` rounds of
  ``rl_timesteps_per_epoch`` env steps, with no random warm-up (``learning_starts=0``) and DQN's
  epsilon fixed small, so the fine-tuned agent starts from the pretrained behaviour.

`finetune(model, env, token=token)` patches the model with `adapters.sb3.inject_risk` and wraps the
env with `RiskObservationWrapper`; ``token=None`` runs the very same procedure on the unpatched model:
the paper's "fine-tuned w/o VLAAD" control.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from highway_env.vehicle.behavior import IDMVehicle
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.utils import ConstantSchedule, LinearSchedule, obs_as_tensor

from vlaad_plugin.adapters.sb3 import (
    RiskObservationWrapper,
    copy_model,
    inject_risk,
    risk_parameters,
)
from vlaad_plugin.policies.expert import PrivilegedExpert
from vlaad_plugin.strict import StrictConfig, check_choice, check_float, check_int

__all__ = [
    "SB3FinetuneConfig",
    "SB3FinetuneResult",
    "behaviour_clone",
    "collect_relabelled",
    "finetune",
    "idm_expert",
    "resolve_expert",
    "rl_finetune",
]

MODES = ("bc", "rl")


@dataclass(frozen=True)
class SB3FinetuneConfig(StrictConfig):
    """Fine-tuning hyperparameters (defaults: the paper's 5 epochs at lr 1e-4).

    Attributes:
        mode: "bc" (behaviour cloning on expert-relabelled states) or "rl" (`model.learn`).
        epochs: passes over the BC dataset, or RL rounds.
        learning_rate: constant learning rate.
        batch_size: BC minibatch size.
        bc_states: states collected for the BC dataset.
        beta: probability that the expert (not the policy) drives a collection step.
        rl_timesteps_per_epoch: env steps per RL epoch.
        exploration_eps: DQN's fixed epsilon during RL fine-tuning.
        dqn_margin: DQfD margin for DQN behaviour cloning.
        seed: seed for collection and minibatch order.
    """

    mode: str = "bc"
    epochs: int = 5
    learning_rate: float = 1e-4
    batch_size: int = 64
    bc_states: int = 512
    beta: float = 0.5
    rl_timesteps_per_epoch: int = 256
    exploration_eps: float = 0.05
    dqn_margin: float = 0.8
    seed: int = 0

    def __post_init__(self) -> None:
        check_choice(self, "mode", MODES)
        for name in ("epochs", "batch_size", "bc_states", "rl_timesteps_per_epoch"):
            check_int(self, name, minimum=1)
        check_float(self, "learning_rate", minimum=0.0, inclusive=False)
        if self.learning_rate > 1:
            raise ValueError(
                f"SB3FinetuneConfig.learning_rate: expected a number in (0, 1], got "
                f"{self.learning_rate!r}"
            )
        for name in ("beta", "exploration_eps"):
            check_float(self, name, minimum=0.0, maximum=1.0)
        check_float(self, "dqn_margin", minimum=0.0)
        check_int(self, "seed")


@dataclass
class SB3FinetuneResult:
    """What `finetune` returns: the model and per-epoch figures."""

    model: Any
    config: SB3FinetuneConfig
    with_token: bool
    epoch_losses: list[float] = field(default_factory=list)
    epoch_seconds: list[float] = field(default_factory=list)
    collect_seconds: float = 0.0
    risk_weight_change: float = 0.0  # max |Δ| over risk_* parameters (0 without a token)

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "with_token": self.with_token,
            "epoch_losses": self.epoch_losses,
            "epoch_seconds": self.epoch_seconds,
            "collect_seconds": self.collect_seconds,
            "risk_weight_change": self.risk_weight_change,
        }


# --------------------------------------------------------------------------------- experts
def idm_expert(env: Any, cruise_speed: float = 25.0) -> np.ndarray:
    """A simple lane-keeping IDM expert for `vlaad_plugin.sim` continuous control.

    Returns (2,) float32 [acceleration, steering] normalised to [-1, 1] by the env's ranges
    (make_env: ±5 m/s², ±π/4). A fallback for when `vlaad_plugin.policies.expert` is absent.
    """
    base = env.unwrapped
    ego = base.vehicle
    if ego.crashed:
        return np.zeros(2, dtype=np.float32)
    idm = IDMVehicle(
        ego.road,
        ego.position,
        heading=ego.heading,
        speed=ego.speed,
        target_lane_index=ego.lane_index,
        target_speed=cruise_speed,
    )
    idm.enable_lane_change = False
    idm.act()
    config = base.config.get("action", {})
    config = config.get("action_config", config)
    acc_hi = float(np.max(np.abs(config.get("acceleration_range", [-5.0, 5.0]))))
    steer_hi = float(np.max(np.abs(config.get("steering_range", [-math.pi / 4, math.pi / 4]))))
    action = [idm.action["acceleration"] / acc_hi, idm.action["steering"] / steer_hi]
    return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


def resolve_expert(expert: Any = None) -> Callable[[Any], Any]:
    """`expert(env) -> action`: a callable, an object with `.act(env)`, or None (the project's
    privileged expert)."""
    if expert is None:
        expert = PrivilegedExpert()
    if hasattr(expert, "act"):
        return expert.act
    if callable(expert):
        return expert
    raise TypeError(
        f"expert: expected a callable env -> action or an object with .act(env), got {type(expert).__name__}"
    )


# --------------------------------------------------------------------------------- data
def collect_relabelled(
    model: Any,
    env: Any,
    expert: Callable[[Any], Any],
    states: int,
    *,
    beta: float = 0.5,
    seed: int = 0,
    expert_env: Any = None,
) -> dict[str, Any]:
    """Visit `states` states with a policy/expert mixture; label each with the expert's action.

    Args:
        model: the SB3 model whose policy drives with probability 1 - beta.
        env: the env the model observes (risk-wrapped when the model is).
        expert: `expert(env) -> action` in the env's action space.
        states: dataset size.
        beta: probability that the expert's action is executed.
        seed: seeds the mixture and the env resets.
        expert_env: the env handed to the expert (default `env`; e.g. the un-wrapped env).

    Returns:
        `{"obs": array or {key: array}, "actions": (N, ...) array}`.
    """
    rng = np.random.default_rng(seed)
    expert_env = env if expert_env is None else expert_env
    observations: list[Any] = []
    actions: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    episode = 0
    while len(actions) < states:
        label = np.asarray(expert(expert_env))
        observations.append(obs)
        actions.append(label)
        if rng.random() < beta:
            act = label
        else:
            act, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(act)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    if isinstance(observations[0], dict):
        stacked: Any = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    else:
        stacked = np.stack(observations)
    return {"obs": stacked, "actions": np.stack(actions)}


# --------------------------------------------------------------------------------- BC
def _fresh_optimizers(model: Any, lr: float) -> list[tuple[Any, list]]:
    """(optimizer, modules) pairs, built fresh from the policy's own optimizer class/kwargs."""
    policy = model.policy
    make = policy.optimizer_class
    kwargs = dict(policy.optimizer_kwargs or {})
    name = type(model).__name__
    if name in ("SAC", "TD3"):
        return [(make(policy.actor.parameters(), lr=lr, **kwargs), [policy.actor])]
    if name == "DQN":
        return [(make(policy.q_net.parameters(), lr=lr, **kwargs), [policy.q_net])]
    return [(make(policy.parameters(), lr=lr, **kwargs), [policy])]


def _bc_loss(model: Any, obs: Any, actions: Any, margin: float):

    policy, name = model.policy, type(model).__name__
    if name == "DQN":
        q = policy.q_net(obs)  # (B, A)
        target = actions.long().reshape(-1)
        bonus = torch.full_like(q, margin).scatter(1, target[:, None], 0.0)
        return ((q + bonus).max(dim=1).values - q.gather(1, target[:, None]).squeeze(1)).mean()
    if name in ("SAC", "TD3"):
        scaled = torch.as_tensor(
            policy.scale_action(actions.cpu().numpy()), dtype=torch.float32, device=actions.device
        ).clamp(-1 + 1e-4, 1 - 1e-4)
        if name == "TD3":
            return torch.mean((policy.actor(obs) - scaled) ** 2)
        mean, log_std, kwargs = policy.actor.get_action_dist_params(obs)
        dist = policy.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
        return -dist.log_prob(scaled).mean()
    if isinstance(model.action_space, spaces.Box):
        actions = actions.clamp(
            torch.as_tensor(model.action_space.low, device=actions.device),
            torch.as_tensor(model.action_space.high, device=actions.device),
        )
    _, log_prob, _ = policy.evaluate_actions(obs, actions)
    return -log_prob.mean()


def _sync_targets(model: Any) -> None:
    policy, name = model.policy, type(model).__name__
    if name == "DQN":
        policy.q_net_target.load_state_dict(policy.q_net.state_dict())
    elif name == "TD3":
        policy.actor_target.load_state_dict(policy.actor.state_dict())


def behaviour_clone(
    model: Any,
    data: dict[str, Any],
    *,
    epochs: int = 5,
    learning_rate: float = 1e-4,
    batch_size: int = 64,
    seed: int = 0,
    dqn_margin: float = 0.8,
    on_step: Callable[[float], None] | None = None,
) -> tuple[list[float], list[float]]:
    """`epochs` passes over `data` (from `collect_relabelled`); returns (mean loss, seconds) per epoch.

    Counts the optimiser steps it takes and raises if they differ from epochs * batches.
    ``on_step`` is called with each step's loss. Reseeds torch from ``seed`` first, so two runs
    on the same model and data (a token row and its control) see the same random draws.
    """
    obs_all, act_all = data["obs"], np.asarray(data["actions"])
    n = len(act_all)
    if n == 0:
        raise ValueError("expected a non-empty BC dataset, got 0 states")
    device = model.device
    optimizers = _fresh_optimizers(model, learning_rate)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    losses, seconds, steps = [], [], 0
    batches = math.ceil(n / batch_size)
    model.policy.set_training_mode(True)
    try:
        for _ in range(epochs):
            start, total = time.perf_counter(), 0.0
            order = rng.permutation(n)
            for b in range(batches):
                idx = order[b * batch_size : (b + 1) * batch_size]
                if isinstance(obs_all, dict):
                    batch_obs = obs_as_tensor({k: v[idx] for k, v in obs_all.items()}, device)
                else:
                    batch_obs = obs_as_tensor(obs_all[idx], device)
                batch_act = torch.as_tensor(act_all[idx], device=device)
                loss = _bc_loss(model, batch_obs, batch_act, dqn_margin)
                for opt, _ in optimizers:
                    opt.zero_grad()
                loss.backward()
                max_norm = getattr(model, "max_grad_norm", None)
                if max_norm:
                    torch.nn.utils.clip_grad_norm_(model.policy.parameters(), max_norm)
                for opt, _ in optimizers:
                    opt.step()
                steps += 1
                if on_step is not None:
                    on_step(float(loss.detach()))
                total += float(loss.detach()) * len(idx)
            losses.append(total / n)
            seconds.append(time.perf_counter() - start)
    finally:
        model.policy.set_training_mode(False)
    if steps != epochs * batches:
        raise RuntimeError(f"expected {epochs * batches} optimiser steps, took {steps}")
    _sync_targets(model)
    return losses, seconds


# --------------------------------------------------------------------------------- RL
def _prepare_rl(model: Any, learning_rate: float, exploration_eps: float) -> None:

    model.learning_rate = learning_rate
    model.lr_schedule = ConstantSchedule(learning_rate)
    if hasattr(model, "learning_starts"):
        model.learning_starts = 0  # no random warm-up: start from the pretrained behaviour
    if hasattr(model, "exploration_schedule"):
        model.exploration_initial_eps = model.exploration_final_eps = exploration_eps
        model.exploration_schedule = LinearSchedule(exploration_eps, exploration_eps, 1.0)
        model.exploration_rate = exploration_eps
    if getattr(model, "ent_coef_optimizer", None) is not None:
        for group in model.ent_coef_optimizer.param_groups:
            group["lr"] = learning_rate


def rl_finetune(
    model: Any,
    *,
    epochs: int = 5,
    timesteps_per_epoch: int = 256,
    learning_rate: float = 1e-4,
    exploration_eps: float = 0.05,
) -> tuple[list[float], list[float]]:
    """`epochs` rounds of `model.learn(timesteps_per_epoch)` at a constant lr.

    Returns (mean episode reward seen in the round (NaN if no episode ended), seconds) per epoch.
    """
    if model.get_env() is None:
        raise ValueError("rl_finetune needs the model's env: pass env= to inject_risk / set_env")
    _prepare_rl(model, learning_rate, exploration_eps)
    if not getattr(model, "_custom_logger", False):
        # SB3's default logger makes an empty /tmp/SB3-<time> folder per learn() call; log to
        # stdout only (as verbose asks) and create nothing on disk.

        formats = [HumanOutputFormat(sys.stdout)] if model.verbose >= 1 else []
        model.set_logger(Logger(folder=None, output_formats=formats))
    rewards, seconds = [], []
    for _ in range(epochs):
        start, before = time.perf_counter(), model.num_timesteps
        model.learn(timesteps_per_epoch, reset_num_timesteps=False)
        if model.num_timesteps - before < timesteps_per_epoch:
            raise RuntimeError(
                f"expected >= {timesteps_per_epoch} env steps this epoch, took {model.num_timesteps - before}"
            )
        seconds.append(time.perf_counter() - start)
        ep = [e["r"] for e in (model.ep_info_buffer or [])]
        rewards.append(float(np.mean(ep)) if ep else float("nan"))
    return rewards, seconds


# --------------------------------------------------------------------------------- entry point
def finetune(
    model: Any,
    env: Any,
    *,
    token: Any = None,
    expert: Any = None,
    config: SB3FinetuneConfig | None = None,
    frame_fn: Callable[[Any], np.ndarray] | None = None,
) -> SB3FinetuneResult:
    """Fine-tune a pretrained SB3 model for `config.epochs` epochs at `config.learning_rate`.

    Args:
        model: the pretrained model (not modified when a token is given: a patched copy is trained).
        env: a single gymnasium env (not risk-wrapped; the wrapper is added here when a token is given).
        token: a `RiskToken`, or None for the "w/o VLAAD" control (same procedure, no token).
        expert: for mode "bc": see `resolve_expert`.
        config: `SB3FinetuneConfig` (default: bc, 5 epochs, lr 1e-4).
        frame_fn: `env -> frame` for the risk wrapper (default `adapters.sb3.grab_frame`).

    Returns:
        `SB3FinetuneResult` with the fine-tuned model and per-epoch losses / rewards and seconds.
    """
    config = config or SB3FinetuneConfig()
    if token is not None:
        train_env = RiskObservationWrapper(env, token, frame_fn=frame_fn)
        model = inject_risk(model, env=train_env)
    else:  # the control: the same fresh copy (optimiser state, buffers), without the token
        train_env = env
        model = copy_model(model, env=train_env)
    names = set(risk_parameters(model.policy))
    before = {n: p.detach().clone() for n, p in model.policy.named_parameters() if n in names}
    result = SB3FinetuneResult(model=model, config=config, with_token=token is not None)
    torch.manual_seed(config.seed)
    if config.mode == "bc":
        start = time.perf_counter()
        data = collect_relabelled(
            model,
            train_env,
            resolve_expert(expert),
            config.bc_states,
            beta=config.beta,
            seed=config.seed,
            expert_env=env,
        )
        result.collect_seconds = time.perf_counter() - start
        result.epoch_losses, result.epoch_seconds = behaviour_clone(
            model,
            data,
            epochs=config.epochs,
            learning_rate=config.learning_rate,
            batch_size=config.batch_size,
            seed=config.seed,
            dqn_margin=config.dqn_margin,
        )
    else:
        result.epoch_losses, result.epoch_seconds = rl_finetune(
            model,
            epochs=config.epochs,
            timesteps_per_epoch=config.rl_timesteps_per_epoch,
            learning_rate=config.learning_rate,
            exploration_eps=config.exploration_eps,
        )
    params = dict(model.policy.named_parameters())
    if before:
        result.risk_weight_change = max(
            float((params[n].detach() - v).abs().max()) for n, v in before.items()
        )
    return result
