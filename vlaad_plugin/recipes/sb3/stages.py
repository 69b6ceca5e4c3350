"""The SB3 recipe's stages: a Stable-Baselines3 PPO behaviour-cloned on the expert, its shared
fine-tuning set and the three fine-tuned rows.

- ``baseline``: PPO behaviour-cloned on the privileged expert's demonstrations on the train-split
  scenario configurations (`vlaad_plugin.recipes.sb3.finetune.behaviour_clone`, NLL of the expert
  action).
- ``finetune_no_token`` / ``finetune_vlaad`` / ``finetune_vlaad_mil``: 5 epochs of behaviour
  cloning at lr 1e-4 from the pretrained model on **one** shared fine-tuning set (fresh expert
  episodes + DAgger states driven by the pretrained policy half of the time, all labelled by the
  expert); the token rows are `adapters.sb3.inject_risk` copies reading ``{"obs", "risk"}``, the
  control is `adapters.sb3.copy_model`. The set stores the frames of its states at the frame
  rate, so each token's risk is computed on the very same states (token stepped every control
  tick with the closed loop's ``frame_stride``, as in closed loop).

- ``finetune_oracle`` / ``finetune_placebo`` (`sb3_finetune_diagnosis`, when asked): the same
  fine-tune fed the oracle risk the set recorded for every state, or the VLAAD-MIL risk of another
  episode (`vlaad_plugin.recipes.diagnosis`).

Checkpoints are `adapters.sb3.save_pretrained` directories (config.json + policy.safetensors); the
fine-tuning set is one safetensors file.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load_file, save
from stable_baselines3 import PPO

from vlaad_plugin._io import atomic_write_bytes
from vlaad_plugin.adapters.sb3 import (
    copy_model,
    from_pretrained,
    grab_frame,
    inject_risk,
    risk_parameters,
    save_pretrained,
)
from vlaad_plugin.closedloop.routes import parse_config_name
from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.recipes.base import FINETUNE_ROWS, Episode
from vlaad_plugin.recipes.diagnosis import ORACLE_COLUMN, diagnosis_risk
from vlaad_plugin.recipes.sb3.finetune import behaviour_clone, collect_relabelled, resolve_expert
from vlaad_plugin.sim.env import make_env
from vlaad_plugin.sim.oracle import oracle_risk
from vlaad_plugin.token import RiskToken

__all__ = [
    "PRETRAIN_EPOCH_FACTOR",
    "PRETRAIN_LR",
    "sb3_env",
    "new_sb3_model",
    "sb3_pretrain",
    "sb3_finetune_data",
    "sb3_finetune_rows",
    "sb3_finetune_diagnosis",
    "risk_for_states",
]

PRETRAIN_LR = 1e-3
# The MLP's behaviour cloning is cheap: this many epochs per preset pretrain epoch.
PRETRAIN_EPOCH_FACTOR = 10


def sb3_env(config_name: str, frame_size: int, duration_s: float, rates: Rates = DEFAULT_RATES):
    """The training env of a ``"<scenario>/v<variant>"`` configuration: Kinematics observation,
    control and physics at the closed loop's control rate."""
    scenario, variant = parse_config_name(config_name)
    return make_env(
        scenario,
        variant=variant,
        frame_size=frame_size,
        control_hz=int(rates.control_hz),
        simulation_hz=int(rates.control_hz),
        observation="kinematics",
        duration_s=float(duration_s),
    )


def new_sb3_model(env: Any, seed: int):
    """A fresh PPO (``MlpPolicy``, two 64-unit layers) on ``env``'s spaces, CPU."""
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
    tick and (every ``frame_stride`` ticks) the rendered frame."""

    def __init__(self, env: Any, frame_stride: int) -> None:
        self.env = env
        self.frame_stride = frame_stride
        # (episode, tick, frame idx, terminal, oracle risk)
        self.emitted: list[tuple[int, int, int, bool, float]] = []
        self.frames: list[np.ndarray] = []
        self._episode, self._tick = -1, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def _emit(self, terminal: bool) -> None:
        idx = -1
        if not terminal and self._tick % self.frame_stride == 0:
            self.frames.append(np.asarray(grab_frame(self.env), dtype=np.uint8))
            idx = len(self.frames) - 1
        # The oracle reads the state (never steps it): the diagnosis rows' risk of this state.
        self.emitted.append((self._episode, self._tick, idx, terminal, oracle_risk(self.env)))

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


def _collect(model, config_name, seconds, frame_size, seed, beta, record, rates):
    states = max(1, rates.ticks(seconds))
    env = sb3_env(config_name, frame_size, seconds, rates)
    wrapped = _FrameRecorder(env, rates.frame_stride) if record else env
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
        ORACLE_COLUMN: np.array([e[4] for e in kept], np.float32),
        "frames": np.stack(wrapped.frames).astype(np.uint8),  # (F, S, S, 3)
    }
    return data, meta


def sb3_pretrain(
    episodes: Sequence[Episode],
    out_dir: str | os.PathLike,
    *,
    epochs: int,
    frame_size: int,
    seed: int,
    rates: Rates = DEFAULT_RATES,
) -> dict[str, Any]:
    """Behaviour-clone a fresh PPO on expert demonstrations (`recipes.base.demo_episodes`, the
    expert drives: beta 1); saves it to ``out_dir``."""
    torch.manual_seed(seed)
    env = sb3_env(episodes[0].config_name, frame_size, episodes[0].seconds, rates)
    model = new_sb3_model(env, seed)
    env.close()
    parts = []
    for ep in episodes:
        data, _ = _collect(
            model, ep.config_name, ep.seconds, frame_size, ep.seed, 1.0, False, rates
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
    save_pretrained(model, out_dir)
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
    episodes: Sequence[Episode],
    path: str | os.PathLike,
    *,
    frame_size: int,
    rates: Rates = DEFAULT_RATES,
) -> dict[str, Any]:
    """The shared fine-tuning set (`recipes.base.finetune_episodes`: expert episodes, beta 1, and
    DAgger episodes of the pretrained policy, beta 0.5), expert-labelled, with their frames at the
    frame rate; written to ``path``."""
    model = from_pretrained(pretrained_dir)
    parts = []
    for ep in episodes:
        data, meta = _collect(
            model, ep.config_name, ep.seconds, frame_size, ep.seed, ep.beta, True, rates
        )
        parts.append((data, meta, ep.beta))
    obs, actions, episode, frame_idx, frames, source, oracle = [], [], [], [], [], [], []
    n_frames = n_episodes = 0
    for data, meta, beta in parts:
        obs.append(data["obs"])
        actions.append(data["actions"])
        episode.append(meta["episode"] + n_episodes)
        frame_idx.append(np.where(meta["frame"] >= 0, meta["frame"] + n_frames, -1))
        frames.append(meta["frames"])
        oracle.append(meta[ORACLE_COLUMN])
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
        ORACLE_COLUMN: np.concatenate(oracle),  # (N,) the oracle risk of each state
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(path), save(tensors))
    return {"rows": len(tensors["actions"]), "policy_rows": int((tensors["source"] == 1).sum())}


def risk_for_states(token: Any, data: dict[str, np.ndarray]) -> np.ndarray:
    """The token's risk at every state of the fine-tuning set, stepping it as in closed loop
    (reset per episode, a frame where the set stored one). Returns ``(N, 1)`` float32."""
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
    rates: Rates = DEFAULT_RATES,
) -> dict[str, Any]:
    """The three fine-tuned rows from one pretrained PPO and one data set (same epochs, lr, seed;
    `behaviour_clone` reseeds torch and its shuffling from ``seed`` for each row)."""
    data = load_file(str(data_path))
    pretrained = from_pretrained(pretrained_dir)
    out = {}
    for row, scorer in FINETUNE_ROWS:
        risk = None
        if scorer is not None:
            token = RiskToken.from_pretrained(scorer_dirs[scorer], frame_stride=rates.frame_stride)
            risk = risk_for_states(token, data)
        out[row] = _finetune_row(pretrained, data, risk, row_dirs[row], epochs, lr, seed)
    return out


def sb3_finetune_diagnosis(
    pretrained_dir: str | os.PathLike,
    data_path: str | os.PathLike,
    rows: Sequence[tuple[str, str]],
    row_dirs: dict[str, Path],
    scorer_dirs: dict[str, Path],
    *,
    epochs: int,
    lr: float,
    seed: int,
    rates: Rates = DEFAULT_RATES,
) -> dict[str, Any]:
    """The diagnosis rows (``[(row, "oracle" | "placebo")]``) on the same set, as the token rows."""
    data = load_file(str(data_path))
    pretrained = from_pretrained(pretrained_dir)
    out, mil = {}, None
    for row, kind in rows:
        if kind == "placebo" and mil is None:
            token = RiskToken.from_pretrained(
                scorer_dirs["vlaad_mil"], frame_stride=rates.frame_stride
            )
            mil = risk_for_states(token, data).reshape(-1)
        risk = diagnosis_risk(kind, data, mil_risk=mil, seed=seed).reshape(-1, 1)
        out[row] = _finetune_row(pretrained, data, risk, row_dirs[row], epochs, lr, seed)
    return out


def _finetune_row(pretrained, data, risk, row_dir, epochs: int, lr: float, seed: int):
    """One row: the pretrained model (risk-injected when ``risk`` (N, 1) is given) behaviour-
    cloned on the set; saved to ``row_dir``."""
    t0 = time.perf_counter()
    if risk is None:
        model = copy_model(pretrained)
        obs: Any = data["obs"]
    else:
        model = inject_risk(pretrained)
        obs = {"obs": data["obs"], "risk": np.asarray(risk, np.float32)}
    names = set(risk_parameters(model.policy))
    before = {n: p.detach().clone() for n, p in model.policy.named_parameters() if n in names}
    losses, _ = behaviour_clone(
        model,
        {"obs": obs, "actions": data["actions"]},
        epochs=epochs,
        learning_rate=lr,
        seed=seed,
    )
    save_pretrained(model, row_dir)
    out = {
        "epochs": epochs,
        "lr": lr,
        "steps": epochs * math.ceil(len(data["actions"]) / 64),
        "final_loss": losses[-1],
        "seconds": time.perf_counter() - t0,
    }
    if risk is not None:
        params = dict(model.policy.named_parameters())
        out["mean_risk"] = float(obs["risk"].mean())
        out["risk_weight_change"] = max(
            float((params[n].detach() - v).abs().max()) for n, v in before.items()
        )
    return out
