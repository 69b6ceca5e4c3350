"""The clocks: control rate, frame rate and the stride between them, declared once.

The paper's setting is a 20 Hz control loop with a 4 Hz risk token (a frame every 5th tick).
`DEFAULT_RATES` is that setting; everything that needs a rate (the simulator, the token, the
datasets, the recipes) takes a `Rates` instead of redeclaring a constant.
"""

from __future__ import annotations

from dataclasses import dataclass

from vlaad_plugin.strict import StrictConfig, check_float

__all__ = ["Rates", "DEFAULT_RATES"]


@dataclass(frozen=True)
class Rates(StrictConfig):
    """Control and frame rates of a closed loop.

    Attributes:
        control_hz: control ticks per second (the policy acts every tick).
        frame_hz: camera frames per second seen by the token; must divide ``control_hz``.
    """

    control_hz: float = 20.0
    frame_hz: float = 4.0

    def __post_init__(self) -> None:
        check_float(self, "control_hz", minimum=0.0, inclusive=False)
        check_float(self, "frame_hz", minimum=0.0, inclusive=False)
        ratio = self.control_hz / self.frame_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                "Rates: frame_hz must divide control_hz (a frame every control_hz / frame_hz "
                f"ticks); got control_hz={self.control_hz:g}, frame_hz={self.frame_hz:g}"
            )

    @property
    def frame_stride(self) -> int:
        """Control ticks per frame (5 at 20 Hz / 4 Hz)."""
        return int(round(self.control_hz / self.frame_hz))

    @property
    def tick_s(self) -> float:
        """Seconds per control tick."""
        return 1.0 / self.control_hz

    @property
    def frame_s(self) -> float:
        """Seconds per frame."""
        return 1.0 / self.frame_hz

    def ticks(self, seconds: float) -> int:
        """Whole control ticks in ``seconds``."""
        return int(round(seconds * self.control_hz))


DEFAULT_RATES = Rates()
