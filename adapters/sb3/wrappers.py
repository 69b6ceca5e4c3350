"""The risk token as an SB3 observation: gymnasium / VecEnv wrappers that add `{"risk": (1,)}`::

env = RiskObservationWrapper(env, token)          # obs -> {"obs": obs, "risk": (1,) float32}
venv = make_risk_vec_env([make_env] * 4, token)   # one batched token call per vector step
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecNormalize

__all__ = [
    "FRAME_KEY",
    "OBS_KEY",
    "RISK_KEY",
    "FrameInfoWrapper",
    "RiskObservationWrapper",
    "RiskVecEnvWrapper",
    "carry_vec_normalize",
    "grab_frame",
    "make_risk_vec_env",
    "risk_observation_space",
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


def grab_frame(env: gym.Env) -> np.ndarray:
    """One `(H, W, 3)` uint8 RGB frame of `env`'s current state.

    highway-env: `vlaad_plugin.sim.render_frame` when available, else `env.render()` with the
    viewer's auto-render flag switched back off (left on, every later `step` redraws each
    simulation sub-step and throws the frames away). Other envs: `env.render()` (rgb_array mode).
    """
    base = env.unwrapped
    if hasattr(base, "enable_auto_render"):  # highway-env AbstractEnv
        try:  # local: the sim room needs the [highway] extra, plain highway-env envs do not
            from vlaad_plugin.sim.env import render_frame
        except ImportError:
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
