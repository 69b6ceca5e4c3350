"""The closed-loop table for other policies: `vlaad demo --policy sb3`.

The same rows as the TF++ table, for a Stable-Baselines3 PPO (``MlpPolicy`` on highway-env's
``Kinematics`` observation) driving at the rollout's 20 Hz:

- ``baseline``: PPO behaviour-cloned on the privileged expert's demonstrations on the train-split
  scenario configurations (`vlaad_plugin.finetune_sb3.behaviour_clone`, NLL of the expert action).
- ``finetune_no_token`` / ``finetune_vlaad`` / ``finetune_vlaad_mil``: 5 epochs of behaviour
  cloning at lr 1e-4 from the pretrained model on **one** shared fine-tuning set (fresh expert
  episodes + DAgger states driven by the pretrained policy half of the time, all labelled by the
  expert); the token rows are `adapters.sb3.inject_risk` copies reading ``{"obs", "risk"}``, the
  control is `adapters.sb3.copy_model`. The set stores the 4 Hz frames of its states, so each
  token's risk is computed on the very same states (token stepped at 20 Hz, ``frame_stride`` 5, as
  in closed loop).

Checkpoints are `adapters.sb3.save_risk_model` directories (config.json + policy.safetensors); the
fine-tuning set is one safetensors file. Agents reach `closedloop.rollout.evaluate` as the picklable
`SB3AgentFactory`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory

__all__ = [
    "CONTROL_HZ",
    "FRAME_STRIDE",
    "SB3AgentFactory",
    "sb3_env",
    "new_sb3_model",
    "sb3_pretrain",
    "sb3_finetune_data",
    "sb3_finetune_rows",
    "risk_for_states",
]

CONTROL_HZ = 20  # the rollout's control rate (closedloop.rollout.RolloutConfig.control_hz)
FRAME_STRIDE = 5  # 4 Hz token frames at 20 Hz ticks
PRETRAIN_LR = 1e-3
# The MLP's behaviour cloning is cheap: this many epochs per preset pretrain epoch.
PRETRAIN_EPOCH_FACTOR = 10


def _parse(config_name: str) -> tuple[str, int]:
    scenario, _, v = config_name.rpartition("/v")
    return scenario, int(v)


def sb3_env(config_name: str, frame_size: int, duration_s: float):
    """The training env of a ``"<scenario>/v<variant>"`` configuration: Kinematics observation,
    20 Hz control and physics (the rollout's rates)."""
    from vlaad_plugin.sim.env import make_env

    scenario, variant = _parse(config_name)
    return make_env(
        scenario,
        variant=variant,
        frame_size=frame_size,
        control_hz=CONTROL_HZ,
        simulation_hz=CONTROL_HZ,
        observation="kinematics",
        duration_s=float(duration_s),
    )


def new_sb3_model(env: Any, seed: int):
    """A fresh PPO (``MlpPolicy``, two 64-unit layers) on ``env``'s spaces, CPU."""
    from stable_baselines3 import PPO

    return PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=64,
        seed=int(seed),
        device="cpu",
        verbose=0,
        policy_kwargs={"net_arch": [64, 64]},
    )


class _FrameRecorder:
    """Wraps a CollideEnv for `collect_relabelled`: records, per emitted observation, its episode,
    tick and (every `FRAME_STRIDE` ticks) the rendered frame."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.emitted: list[tuple[int, int, int, bool]] = []  # (episode, tick, frame idx, terminal)
        self.frames: list[np.ndarray] = []
        self._episode, self._tick = -1, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def _emit(self, terminal: bool) -> None:
        idx = -1
        if not terminal and self._tick % FRAME_STRIDE == 0:
            from vlaad_plugin.adapters.sb3 import grab_frame

            self.frames.append(np.asarray(grab_frame(self.env), dtype=np.uint8))
            idx = len(self.frames) - 1
        self.emitted.append((self._episode, self._tick, idx, terminal))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        out = self.env.reset(seed=seed, options=options)
        self._episode += 1
        self._tick = 0
        self._emit(False)
        return out

    def step(self, action):
        out = self.env.step(action)
        self._tick += 1
        self._emit(bool(out[2] or out[3]))
        return out


def _collect(model, config_name, seconds, frame_size, seed, beta, record):
    from vlaad_plugin.finetune_sb3 import collect_relabelled, resolve_expert

    states = max(1, int(round(seconds * CONTROL_HZ)))
    env = sb3_env(config_name, frame_size, seconds)
    wrapped = _FrameRecorder(env) if record else env
    try:
        data = collect_relabelled(
            model,
            wrapped,
            resolve_expert(None),
            states,
            beta=beta,
            seed=seed,
            expert_env=env,
        )
    finally:
        env.close()
    if not record:
        return data, None
    # collect_relabelled keeps every emitted observation except terminal ones (it resets) and the
    # last one (the loop ends): the first `states` non-terminal emissions are its rows.
    kept = [e for e in wrapped.emitted if not e[3]][:states]
    if len(kept) != len(data["actions"]):
        raise RuntimeError(f"expected {len(data['actions'])} recorded states, got {len(kept)}")
    meta = {
        "episode": np.array([e[0] for e in kept], np.int64),
        "tick": np.array([e[1] for e in kept], np.int64),
        "frame": np.array([e[2] for e in kept], np.int64),
        "frames": np.stack(wrapped.frames).astype(np.uint8),  # (F, S, S, 3)
    }
    return data, meta


def sb3_pretrain(
    train_configs: Sequence[str],
    out_dir: str | os.PathLike,
    *,
    episodes: int,
    seconds: float,
    epochs: int,
    frame_size: int,
    seed: int,
    seed_base: int,
) -> dict[str, Any]:
    """Behaviour-clone a fresh PPO on expert demonstrations; saves it to ``out_dir``."""
    import torch

    from vlaad_plugin.adapters.sb3 import save_risk_model
    from vlaad_plugin.finetune_sb3 import behaviour_clone

    torch.manual_seed(seed)
    env = sb3_env(train_configs[0], frame_size, seconds)
    model = new_sb3_model(env, seed)
    env.close()
    parts = []
    for e in range(episodes):
        for k, c in enumerate(train_configs):
            data, _ = _collect(
                model, c, seconds, frame_size, seed_base + 1000 * seed + 100 * e + k, 1.0, False
            )
            parts.append(data)
    data = {
        "obs": np.concatenate([p["obs"] for p in parts]),
        "actions": np.concatenate([p["actions"] for p in parts]),
    }
    n_epochs = PRETRAIN_EPOCH_FACTOR * int(epochs)
    losses, secs = behaviour_clone(
        model, data, epochs=n_epochs, learning_rate=PRETRAIN_LR, seed=seed
    )
    save_risk_model(model, out_dir)
    return {
        "rows": len(data["actions"]),
        "epochs": n_epochs,
        "lr": PRETRAIN_LR,
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "seconds": float(sum(secs)),
    }


def sb3_finetune_data(
    pretrained_dir: str | os.PathLike,
    train_configs: Sequence[str],
    path: str | os.PathLike,
    *,
    expert_episodes: int,
    expert_seconds: float,
    dagger_episodes: int,
    dagger_seconds: float,
    frame_size: int,
    seed: int,
    seed_base: int,
) -> dict[str, Any]:
    """The shared fine-tuning set: expert episodes (beta 1) + DAgger episodes of the pretrained
    policy (beta 0.5), expert-labelled, with their 4 Hz frames; written to ``path``."""
    from safetensors.numpy import save

    from vlaad_plugin._io import atomic_write_bytes
    from vlaad_plugin.adapters.sb3 import load_risk_model

    model = load_risk_model(pretrained_dir)
    parts = []
    plan = [(e, 1.0, expert_seconds, 0) for e in range(expert_episodes)]
    plan += [(e, 0.5, dagger_seconds, 500) for e in range(dagger_episodes)]
    for e, beta, seconds, offset in plan:
        c = train_configs[e % len(train_configs)]
        s = seed_base + offset + 1000 * seed + e
        data, meta = _collect(model, c, seconds, frame_size, s, beta, True)
        parts.append((data, meta, beta))
    obs, actions, episode, frame_idx, frames, source = [], [], [], [], [], []
    n_frames = n_episodes = 0
    for data, meta, beta in parts:
        obs.append(data["obs"])
        actions.append(data["actions"])
        episode.append(meta["episode"] + n_episodes)
        frame_idx.append(np.where(meta["frame"] >= 0, meta["frame"] + n_frames, -1))
        frames.append(meta["frames"])
        source.append(np.full(len(data["actions"]), 0 if beta == 1.0 else 1, np.int64))
        n_frames += len(meta["frames"])
        n_episodes += int(meta["episode"].max()) + 1
    tensors = {
        "obs": np.concatenate(obs).astype(np.float32),  # (N, V, F)
        "actions": np.concatenate(actions).astype(np.float32),  # (N, 2)
        "episode": np.concatenate(episode),  # (N,)
        "frame": np.concatenate(frame_idx),  # (N,) index into frames, -1: no frame this tick
        "frames": np.concatenate(frames),  # (F, S, S, 3) uint8
        "source": np.concatenate(source),  # (N,) 0 expert-driven, 1 DAgger
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(path), save(tensors))
    return {"rows": len(tensors["actions"]), "policy_rows": int((tensors["source"] == 1).sum())}


def risk_for_states(token: Any, data: dict[str, np.ndarray]) -> np.ndarray:
    """The token's risk at every state of the fine-tuning set, stepping it as in closed loop
    (reset per episode, a frame every `FRAME_STRIDE` ticks). Returns ``(N, 1)`` float32."""
    risk = np.zeros((len(data["actions"]), 1), np.float32)
    frames, frame_idx, episode = data["frames"], data["frame"], data["episode"]
    for i in range(len(risk)):
        if i == 0 or episode[i] != episode[i - 1]:
            token.reset()
        f = frames[frame_idx[i]] if frame_idx[i] >= 0 else None
        risk[i, 0] = float(token.step(f))
    return risk


def sb3_finetune_rows(
    pretrained_dir: str | os.PathLike,
    data_path: str | os.PathLike,
    row_dirs: dict[str, Path],
    scorer_dirs: dict[str, Path],
    *,
    epochs: int,
    lr: float,
    seed: int,
) -> dict[str, Any]:
    """The three fine-tuned rows from one pretrained PPO and one data set (same epochs, lr, seed)."""
    import time

    import torch
    from safetensors.numpy import load_file

    from vlaad_plugin import RiskToken
    from vlaad_plugin.adapters.sb3 import (
        copy_model,
        inject_risk,
        load_risk_model,
        risk_parameter_names,
        save_risk_model,
    )
    from vlaad_plugin.finetune_sb3 import behaviour_clone

    data = load_file(str(data_path))
    pretrained = load_risk_model(pretrained_dir)
    out = {}
    for row, scorer in (
        ("finetune_no_token", None),
        ("finetune_vlaad", "vlaad"),
        ("finetune_vlaad_mil", "vlaad_mil"),
    ):
        t0 = time.perf_counter()
        torch.manual_seed(seed)
        if scorer is None:
            model = copy_model(pretrained)
            obs: Any = data["obs"]
        else:
            token = RiskToken.from_pretrained(scorer_dirs[scorer], frame_stride=FRAME_STRIDE)
            model = inject_risk(pretrained)
            obs = {"obs": data["obs"], "risk": risk_for_states(token, data)}
        names = set(risk_parameter_names(model.policy))
        before = {n: p.detach().clone() for n, p in model.policy.named_parameters() if n in names}
        losses, _ = behaviour_clone(
            model,
            {"obs": obs, "actions": data["actions"]},
            epochs=epochs,
            learning_rate=lr,
            seed=seed,
        )
        save_risk_model(model, row_dirs[row])
        out[row] = {
            "epochs": epochs,
            "lr": lr,
            "steps": epochs * math.ceil(len(data["actions"]) / 64),
            "final_loss": losses[-1],
            "seconds": time.perf_counter() - t0,
        }
        if scorer is not None:
            params = dict(model.policy.named_parameters())
            out[row]["mean_risk"] = float(obs["risk"].mean())
            out[row]["risk_weight_change"] = max(
                float((params[n].detach() - v).abs().max()) for n, v in before.items()
            )
    return out


# ---- closed-loop agent ------------------------------------------------------------------------
class _SB3Agent:
    """An SB3 model behind the rollout protocol: Kinematics observation of the env, plus the risk
    token (stepped with the frame every tick) for risk-injected models."""

    def __init__(self, model: Any, token: Any = None) -> None:
        self.model = model
        self.token = token
        self._observer: tuple[Any, Any] | None = None

    def reset(self) -> None:
        if self.token is not None:
            self.token.reset()

    def _observe(self, env) -> np.ndarray:
        from highway_env.envs.common.observation import observation_factory

        u = env.unwrapped
        if self._observer is None or self._observer[0] is not u:
            self._observer = (u, observation_factory(u, dict(u.config["observation"])))
        return np.asarray(self._observer[1].observe(), dtype=np.float32)  # (V, F)

    def act(self, env, frame) -> np.ndarray:
        obs: Any = self._observe(env)
        if self.token is not None:
            risk = float(self.token.step(frame))
            obs = {"obs": obs, "risk": np.array([risk], np.float32)}
        action, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(action, np.float32).reshape(2)


@dataclass(frozen=True)
class SB3AgentFactory(CheckpointAgentFactory):
    """Builds a closed-loop SB3 agent; ``policy_dir`` is a `save_risk_model` directory."""

    frame_stride: int = FRAME_STRIDE

    def build(self) -> Any:
        from gymnasium import spaces

        from vlaad_plugin.adapters.sb3 import load_risk_model

        model = load_risk_model(self.policy_dir)
        token = self.token()
        if isinstance(model.observation_space, spaces.Dict) != (token is not None):
            raise ValueError(
                f"{self.policy_dir}: expected a risk-injected model with scorer_dir and a plain one "
                f"without, got observation space {model.observation_space} with scorer_dir "
                f"{self.scorer_dir!r}"
            )
        return _SB3Agent(model, token)
