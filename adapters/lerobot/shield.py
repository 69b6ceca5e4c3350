"""The risk shield for LeRobot policies: `ShieldedLeRobotPolicy` wraps ``select_action``.

While the shield (`vlaad_plugin.shield.RiskShield`, one per batch element) is engaged, the
action becomes a stop action: in this project's action convention (``[acceleration, steering]``
in [-1, 1], `vlaad_plugin.recipes.lerobot`) full braking, acceleration -1 with the steering kept
(`brake_tensor`; a zero acceleration would only hold the speed; held on a stopped highway-env car
it reverses it, which `vlaad_plugin.adapters.shield.ShieldedAgent` avoids by braking to a
standstill with the env at hand: pass ``stop=`` for that here). The policy's own
``select_action`` runs on every call, engaged or not, so its action queue (ACT's chunk) advances
as without the shield. Below the threshold the action passes through untouched::

    shielded = ShieldedLeRobotPolicy(policy, ShieldConfig(threshold=0.4), postprocessor=post)
    shielded.reset()                                     # episode start (policy + shield)
    action = shielded.select_action(pre(observation), risk=token.step(frame))

The brake is defined on *post-processed* actions (physical units): pass the policy's
``postprocessor`` and get post-processed actions back; without one the override applies to the
policy's raw output, so pass ``stop=`` in that space.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from vlaad_plugin.adapters.shield import make_shield
from vlaad_plugin.shield import RiskShield, ShieldConfig

__all__ = ["ShieldedLeRobotPolicy", "brake_tensor"]


def brake_tensor(action: torch.Tensor) -> torch.Tensor:
    """``(..., A)`` actions -> a copy with the first component (acceleration) at -1."""
    out = action.clone()
    out[..., 0] = -1.0
    return out


class ShieldedLeRobotPolicy:
    """A LeRobot policy whose ``select_action`` returns a stop action while the risk is high.

    Args:
        policy: a LeRobot policy (``reset()``, ``select_action(batch) -> (B, A)``).
        config: the shield's `ShieldConfig` (one `RiskShield` per batch element).
        postprocessor: the policy's post-processor; given, ``select_action`` returns
            post-processed actions and the stop action is a brake in physical units.
        stop: ``actions -> stop actions`` (default `brake_tensor`).

    Attributes:
        engaged: ``(B,)`` bool of the last call.
    """

    def __init__(
        self,
        policy: Any,
        config: ShieldConfig | None = None,
        *,
        postprocessor: Callable[[torch.Tensor], torch.Tensor] | None = None,
        stop: Callable[[torch.Tensor], torch.Tensor] = brake_tensor,
    ) -> None:
        if not callable(getattr(policy, "select_action", None)):
            raise TypeError(f"expected a LeRobot policy with select_action, got {policy!r}")
        self.policy = policy
        self.config = config or ShieldConfig()
        self.postprocessor = postprocessor
        self.stop = stop
        self.shields: list[RiskShield] = []
        self.engaged = np.zeros(0, bool)

    @property
    def interventions(self) -> int:
        """Calls overridden (per batch element), since construction."""
        return sum(s.interventions for s in self.shields)

    def reset(self) -> None:
        """A new episode: the policy's queue and every shield's state."""
        self.policy.reset()
        for shield in self.shields:
            shield.reset()

    def select_action(self, batch: dict[str, Any], risk: Any) -> torch.Tensor:
        """The policy's action for ``batch``, or the stop action where the shield is engaged.

        Args:
            batch: the pre-processed observation batch.
            risk: this tick's risk: a float, or ``(B,)`` one per batch element.
        """
        action = self.policy.select_action(batch)
        if self.postprocessor is not None:
            action = self.postprocessor(action)
        risks = np.asarray(risk, dtype=np.float64).reshape(-1)
        n = 1 if action.ndim == 1 else int(action.shape[0])
        if risks.size != n:
            raise ValueError(f"expected {n} risk value(s) for a batch of {n}, got {risks.size}")
        if len(self.shields) != n:
            self.shields = [make_shield(self.config) for _ in range(n)]
        self.engaged = np.array([s.update(r) for s, r in zip(self.shields, risks, strict=True)])
        if not self.engaged.any():
            return action
        safe = self.stop(action)
        if action.ndim == 1:
            return safe
        mask = torch.as_tensor(self.engaged, device=action.device).reshape(-1, 1)
        return torch.where(mask, safe, action)
