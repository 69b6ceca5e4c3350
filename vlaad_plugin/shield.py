"""RiskShield: a zero-training safety override driven by the risk token (policy-agnostic core).

The shield is a two-state machine fed one risk per control tick. It *engages* (the caller
overrides the agent's action with a safe one: brake, highway-env's `SLOWER`, a stop action) when
the risk reaches `threshold`, stays engaged for at least `min_hold_ticks` ticks, and *releases*
only once the hold has elapsed and the risk has dropped below `release` (< threshold: hysteresis),
so it does not chatter around the threshold. While the risk stays below the threshold it never
engages: the agent runs exactly as without the shield.

This module knows no policy stack; the adapters (`vlaad_plugin.adapters.carla`, ...) apply its
decision to their own action types.

Example:
    >>> shield = RiskShield(threshold=0.6, min_hold_ticks=10)
    >>> if shield.update(token.step(frame)):   # True: override this tick's action
    ...     control = brake()
    >>> shield.reset()                         # episode ended (the counters keep counting)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .rates import DEFAULT_RATES
from .strict import StrictConfig, check_float, check_int, check_optional_float

__all__ = ["RiskShield", "ShieldConfig", "default_release"]

HYSTERESIS = 0.1
"""Default gap between engaging and releasing (in probability)."""


def default_release(threshold: float) -> float:
    """`threshold - 0.1`, or half the threshold when that would be lower (always > 0)."""
    return max(threshold - HYSTERESIS, 0.5 * threshold)


@dataclass(frozen=True)
class ShieldConfig(StrictConfig):
    """When the shield engages and releases.

    Attributes:
        threshold: engage when the risk is >= this (a probability in (0, 1]). Choose it on the
            training configurations, never on the evaluation routes.
        release: release only when the risk is < this; None: `default_release(threshold)`.
        min_hold_ticks: an engagement lasts at least this many ticks (default 0.5 s at 20 Hz).
    """

    threshold: float = 0.5
    release: float | None = None
    min_hold_ticks: int = DEFAULT_RATES.ticks(0.5)

    def __post_init__(self) -> None:
        check_float(self, "threshold", minimum=0.0, maximum=1.0)
        if self.threshold == 0.0:
            raise ValueError("ShieldConfig.threshold: expected a number > 0.0, got 0.0")
        check_optional_float(self, "release", minimum=0.0, maximum=1.0)
        if self.release is not None and self.release > self.threshold:
            raise ValueError(
                "ShieldConfig.release: expected a number <= threshold "
                f"({self.threshold:g}; release above it would chatter), got {self.release:g}"
            )
        check_int(self, "min_hold_ticks", minimum=1)

    @property
    def release_below(self) -> float:
        """The effective release level."""
        return default_release(self.threshold) if self.release is None else self.release


class RiskShield:
    """The engage / hold / release state machine over a stream of risks.

    Args:
        threshold, release, min_hold_ticks: see `ShieldConfig`.
        config: a `ShieldConfig` instead of the three values.

    Counters (since construction or `reset_counters`, across episodes): `ticks` (updates),
    `interventions` (ticks overridden), `engagements` (times it engaged), `intervention_rate`.
    """

    def __init__(
        self,
        threshold: float = 0.5,
        release: float | None = None,
        min_hold_ticks: int = DEFAULT_RATES.ticks(0.5),
        *,
        config: ShieldConfig | None = None,
    ) -> None:
        if config is None:
            config = ShieldConfig(threshold, release, min_hold_ticks)
        elif not isinstance(config, ShieldConfig):
            raise TypeError(f"config must be a ShieldConfig, got {type(config).__name__}")
        self.config = config
        self._release = config.release_below
        self.reset_counters()
        self.reset()

    def reset(self) -> None:
        """The episode ended: disengage (counters keep counting)."""
        self._engaged = False
        self._held = 0

    def reset_counters(self) -> None:
        self.ticks = 0
        self.interventions = 0
        self.engagements = 0

    @property
    def engaged(self) -> bool:
        """Whether the last `update` overrode the action."""
        return self._engaged

    @property
    def intervention_rate(self) -> float:
        """Fraction of ticks overridden (0.0 before any tick)."""
        return self.interventions / self.ticks if self.ticks else 0.0

    def update(self, risk: Any) -> bool:
        """Feed this tick's risk; True when this tick's action must be overridden."""
        risk = _check_risk(risk)
        if not self._engaged:
            if risk >= self.config.threshold:
                self._engaged, self._held = True, 0
                self.engagements += 1
        elif self._held >= self.config.min_hold_ticks and risk < self._release:
            self._engaged = False
        if self._engaged:
            self._held += 1
            self.interventions += 1
        self.ticks += 1
        return self._engaged

    def __repr__(self) -> str:
        c = self.config
        return (
            f"RiskShield(threshold={c.threshold:g}, release={self._release:g}, "
            f"min_hold_ticks={c.min_hold_ticks}, engaged={self._engaged})"
        )


def _check_risk(risk: Any) -> float:
    if isinstance(risk, bool):
        raise TypeError("risk must be a probability (float), got a bool")
    try:
        value = float(risk)
    except (TypeError, ValueError):
        raise TypeError(f"risk must be a probability (float), got {risk!r}") from None
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise ValueError(
            f"risk must be a finite probability in [0, 1], got {risk!r} (a NaN comes from an "
            "asynchronous token with no score yet: use on_stale='wait' in front of a shield)"
        )
    return value
