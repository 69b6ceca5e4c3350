"""`TimedToken`: the rollout's proxy around an agent's token (time, risk trace, episode counts)."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

__all__ = ["TimedToken"]


class TimedToken:
    """Wraps a ``RiskToken``: forwards every call, times ``step`` and keeps the returned risks.

    `episode_stats` gives the token's ``stats`` for the episode since `start_episode`: a counter
    the token keeps across episodes (a `RiskToken`'s run since construction) as its increase, so
    that a record does not depend on which episodes the same worker ran before; anything else
    (a shield's ``shield_episode``, traces) as the token reports it.
    """

    def __init__(self, token: Any) -> None:
        self.inner = token
        self.seconds = 0.0
        self.calls = 0
        self.trace: list[float] = []
        self._stats_at_start: dict[str, Any] = {}

    def step(self, frames: Any = None):
        t0 = time.perf_counter()
        out = self.inner.step(frames)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        if isinstance(out, float | int):
            self.trace.append(float(out))
        return out

    def reset(self, *args: Any, **kwargs: Any) -> None:
        self.inner.reset(*args, **kwargs)

    def clear(self) -> None:
        self.seconds, self.calls, self.trace = 0.0, 0, []

    def start_episode(self) -> None:
        """Remember the token's counters (after the agent's reset, before its first tick)."""
        self._stats_at_start = self._stats()

    def episode_stats(self) -> dict[str, Any]:
        """The token's stats over the episode since `start_episode`."""
        before = self._stats_at_start
        return {
            k: v - before[k] if _count(v) and _count(before.get(k)) else v
            for k, v in self._stats().items()
        }

    def _stats(self) -> dict[str, Any]:
        stats = getattr(self.inner, "stats", None) or {}
        return dict(stats) if isinstance(stats, Mapping) else {}

    def __getattr__(self, name: str) -> Any:
        # Only reached for attributes this proxy does not define (stats, needs_frame, ...).
        return getattr(self.inner, name)


def _count(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)
