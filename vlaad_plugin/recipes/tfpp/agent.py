"""The TF++ recipe's closed-loop agent: `TFPPAgent` behind the rollout protocol, and its factory."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaad_plugin.adapters.tfpp import from_pretrained
from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory, CollectionDriver
from vlaad_plugin.policies.controller import TFPPAgent
from vlaad_plugin.sim.navigation import navigation_command, route_target_point

__all__ = ["TFPPRouteAgent", "TFPPAgentFactory", "collection_driver"]


class TFPPRouteAgent:
    """`TFPPAgent` behind the rollout protocol (``act(env, frame)``), with the training-time
    navigation command and route target point."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self._command: int | None = None

    @property
    def token(self):
        return self.inner.token

    @token.setter
    def token(self, value) -> None:
        self.inner.token = value

    def reset(self) -> None:
        self.inner.reset()
        self._command = None

    def act(self, env, frame) -> np.ndarray:
        if self._command is None:
            self._command = int(navigation_command(env))
        speed = float(env.unwrapped.vehicle.speed)
        target_point = None
        if self.inner.policy.config.use_target_point:
            target_point = route_target_point(env)
        return self.inner.act(frame, speed, self._command, target_point)


@dataclass(frozen=True)
class TFPPAgentFactory(CheckpointAgentFactory):
    """Builds a closed-loop TF++-style agent; ``policy_dir`` is a
    ``TFPPStylePolicy.save_pretrained`` (or `adapters.tfpp.save_pretrained`) directory."""

    def build(self) -> Any:
        # from_pretrained re-applies inject_risk for a risk-injected checkpoint (its config says so).
        policy = from_pretrained(self.policy_dir)
        return TFPPRouteAgent(TFPPAgent(policy, token=self.token()))


def collection_driver(*, seed: int, checkpoint: str) -> CollectionDriver:
    """A saved TF++-style policy (no token) as `vlaad collect`'s failing agent: ``--failing-agent
    vlaad_plugin.recipes.tfpp.agent:collection_driver --failing-agent-checkpoint DIR``. The
    policy is deterministic, so ``seed`` (the episode's) is not used; a risk-injected checkpoint
    is refused (`TFPPAgent` needs its token)."""
    del seed
    agent = TFPPAgentFactory(str(checkpoint)).build()
    inner = agent.inner
    return CollectionDriver(
        agent,
        frame_size=inner.policy.config.image_size,
        control_hz=inner.controller.config.control_hz,
    )
