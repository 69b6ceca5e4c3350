"""The strict config base and the clocks."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, dataclass

import pytest
from hypothesis import given
from hypothesis import strategies as st

from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.strict import (
    StrictConfig,
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_optional_int,
)


@dataclass(frozen=True)
class Example(StrictConfig):
    epochs: int = 5
    lr: float = 1e-4
    kind: str = "a"
    flag: bool = False
    limit: int | None = None
    sizes: tuple[int, ...] = (1, 2)

    def __post_init__(self) -> None:
        check_int(self, "epochs", minimum=1)
        check_float(self, "lr", minimum=0.0, inclusive=False)
        check_choice(self, "kind", ("a", "b"))
        check_bool(self, "flag")
        check_optional_int(self, "limit", minimum=0)
        object.__setattr__(self, "sizes", tuple(self.sizes))


def test_round_trip_and_plain_types():
    cfg = Example(epochs=3, lr=1, limit=2)
    d = cfg.to_dict()
    assert d == {"epochs": 3, "lr": 1.0, "kind": "a", "flag": False, "limit": 2, "sizes": [1, 2]}
    assert isinstance(cfg.lr, float)
    assert Example.from_dict(d) == cfg


def test_unknown_keys_are_refused_with_the_valid_ones_named():
    with pytest.raises(ValueError, match=r"Example: unknown keys \['epoch'\]; valid keys"):
        Example.from_dict({"epoch": 3})
    with pytest.raises(ValueError, match=r"unknown keys \['lr_scale'\]"):
        Example().replace(lr_scale=2.0)
    with pytest.raises(TypeError, match="expected a dict"):
        Example.from_dict([1])


@pytest.mark.parametrize(
    ("changes", "error", "message"),
    [
        ({"epochs": 0}, ValueError, r"Example.epochs: expected an int >= 1, got 0"),
        ({"epochs": True}, TypeError, r"Example.epochs: expected an int, got True"),
        ({"epochs": 2.0}, TypeError, r"Example.epochs: expected an int, got 2.0"),
        ({"lr": 0.0}, ValueError, r"Example.lr: expected a number > 0.0, got 0.0"),
        ({"lr": float("nan")}, ValueError, r"Example.lr: expected a finite number"),
        ({"lr": "1e-4"}, TypeError, r"Example.lr: expected a number, got '1e-4'"),
        ({"kind": "c"}, ValueError, r"Example.kind: expected one of \('a', 'b'\), got 'c'"),
        ({"flag": 1}, TypeError, r"Example.flag: expected True or False, got 1"),
        ({"limit": -1}, ValueError, r"Example.limit: expected an int >= 0, got -1"),
    ],
)
def test_validation_names_the_field_the_expectation_and_the_value(changes, error, message):
    with pytest.raises(error, match=message):
        Example(**changes)
    with pytest.raises(error, match=message):
        Example().replace(**changes)


def test_configs_are_frozen():
    with pytest.raises(FrozenInstanceError):
        Example().epochs = 2  # type: ignore[misc]


def test_default_rates_are_the_papers():
    assert (DEFAULT_RATES.control_hz, DEFAULT_RATES.frame_hz) == (20.0, 4.0)
    assert DEFAULT_RATES.frame_stride == 5
    assert DEFAULT_RATES.ticks(12.0) == 240
    assert DEFAULT_RATES.tick_s == pytest.approx(0.05)


@given(st.integers(1, 10), st.integers(1, 12))
def test_rates_stride_times_frame_rate_is_the_control_rate(stride, frame_hz):
    rates = Rates(control_hz=stride * frame_hz, frame_hz=frame_hz)
    assert rates.frame_stride == stride
    assert Rates.from_dict(rates.to_dict()) == rates


def test_rates_refuse_a_frame_rate_that_does_not_divide_the_control_rate():
    with pytest.raises(ValueError, match="frame_hz must divide control_hz"):
        Rates(control_hz=10, frame_hz=4)
    with pytest.raises(ValueError, match="frame_hz must divide control_hz"):
        Rates(control_hz=4, frame_hz=20)
    with pytest.raises(ValueError, match=r"Rates.control_hz: expected a number > 0.0"):
        Rates(control_hz=0)
