"""The SB3 recipe's closed-loop agent: an SB3 model on the env's Kinematics observation (+ the risk
token for risk-injected models), and its picklable factory."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import observation_factory

from vlaad_plugin.adapters.sb3 import from_pretrained
from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory

__all__ = ["SB3Agent", "SB3AgentFactory"]


class SB3Agent:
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
    """Builds a closed-loop SB3 agent; ``policy_dir`` is a `save_pretrained` directory."""

    def build(self) -> Any:
        model = from_pretrained(self.policy_dir)
        token = self.token()
        if isinstance(model.observation_space, spaces.Dict) != (token is not None):
            raise ValueError(
                f"{self.policy_dir}: expected a risk-injected model with scorer_dir and a plain one "
                f"without, got observation space {model.observation_space} with scorer_dir "
                f"{self.scorer_dir!r}"
            )
        return SB3Agent(model, token)
