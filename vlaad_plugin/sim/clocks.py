"""The simulator's clocks: the `Rates` an env runs at, and highway-env's constraints on them.

The control and frame rates are a `vlaad_plugin.rates.Rates` (declared once); highway-env adds a
physics clock (``simulation_hz``) that must be a whole multiple of the control rate.
"""

from __future__ import annotations

from vlaad_plugin.rates import DEFAULT_RATES, Rates

__all__ = ["check_simulation_hz", "resolve_rates"]


def resolve_rates(
    rates: Rates | None, *, control_hz: float | None = None, frame_hz: float | None = None
) -> Rates:
    """The env's `Rates`: ``rates``, or one built from the ``control_hz`` / ``frame_hz`` keywords
    (each defaulting to `DEFAULT_RATES`); giving both forms is an error."""
    if rates is not None:
        if control_hz is not None or frame_hz is not None:
            raise ValueError(
                f"pass rates= or control_hz=/frame_hz=, not both; got rates={rates}, "
                f"control_hz={control_hz!r}, frame_hz={frame_hz!r}"
            )
        if not isinstance(rates, Rates):
            raise TypeError(f"rates: expected a vlaad_plugin.rates.Rates, got {rates!r}")
        return rates
    return Rates(
        control_hz=DEFAULT_RATES.control_hz if control_hz is None else control_hz,
        frame_hz=DEFAULT_RATES.frame_hz if frame_hz is None else frame_hz,
    )


def check_simulation_hz(rates: Rates, simulation_hz: float) -> None:
    """highway-env's constraints on top of `Rates`: whole ``control_hz`` and ``simulation_hz``
    in (0, 200] Hz, the physics rate a whole multiple of the control rate."""
    control_hz = rates.control_hz
    for name, value in (("control_hz", control_hz), ("simulation_hz", simulation_hz)):
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value <= 200:
            raise ValueError(f"{name}: expected a number in (0, 200] Hz, got {value!r}")
    if float(control_hz) != int(control_hz) or float(simulation_hz) != int(simulation_hz):
        raise ValueError(
            f"control_hz and simulation_hz: expected whole numbers, got {control_hz}, {simulation_hz}"
        )
    if int(simulation_hz) % int(control_hz):
        raise ValueError(
            f"simulation_hz must be a whole multiple of control_hz (highway-env runs "
            f"int(sim // control) sub-steps per tick); got {simulation_hz} and {control_hz}"
        )
