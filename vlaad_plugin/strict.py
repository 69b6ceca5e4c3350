"""One strict base for every frozen config of the project (no torch import).

Every config is a frozen dataclass deriving from `StrictConfig`: `to_dict()` gives plain JSON
types, `from_dict()` and `replace()` refuse unknown keys and name the valid ones, and
`__post_init__` validates each field with the `check_*` helpers below, whose messages name the
config, the field, what was expected and what arrived::

    @dataclass(frozen=True)
    class FinetuneConfig(StrictConfig):
        epochs: int = 5
        lr: float = 1e-4

        def __post_init__(self) -> None:
            check_int(self, "epochs", minimum=1)
            check_float(self, "lr", minimum=0.0, inclusive=False)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from typing import Any, Self

__all__ = [
    "StrictConfig",
    "check_bool",
    "check_choice",
    "check_float",
    "check_int",
    "check_optional_float",
    "check_optional_int",
]


def _where(config: Any, name: str) -> str:
    return f"{type(config).__name__}.{name}"


def _bounds(minimum, maximum, inclusive: bool) -> str:
    lo, hi = (">=", "<=") if inclusive else (">", "<")
    parts = []
    if minimum is not None:
        parts.append(f"{lo} {minimum}")
    if maximum is not None:
        parts.append(f"{hi} {maximum}")
    return " and ".join(parts)


def _in_bounds(value: float, minimum, maximum, inclusive: bool) -> bool:
    if minimum is not None and (value < minimum if inclusive else value <= minimum):
        return False
    return not (maximum is not None and (value > maximum if inclusive else value >= maximum))


def check_int(
    config: Any, name: str, *, minimum: int | None = None, maximum: int | None = None
) -> None:
    """``config.name`` must be an int (not a bool) within ``[minimum, maximum]``."""
    value = getattr(config, name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{_where(config, name)}: expected an int, got {value!r}")
    if not _in_bounds(value, minimum, maximum, True):
        raise ValueError(
            f"{_where(config, name)}: expected an int {_bounds(minimum, maximum, True)}, "
            f"got {value!r}"
        )


def check_optional_int(config: Any, name: str, **bounds: int | None) -> None:
    """Like `check_int`, with None allowed."""
    if getattr(config, name) is not None:
        check_int(config, name, **bounds)


def check_float(
    config: Any,
    name: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    inclusive: bool = True,
) -> None:
    """``config.name`` must be a finite real number within the bounds (stored as a float)."""
    value = getattr(config, name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{_where(config, name)}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{_where(config, name)}: expected a finite number, got {value!r}")
    if not _in_bounds(value, minimum, maximum, inclusive):
        raise ValueError(
            f"{_where(config, name)}: expected a number {_bounds(minimum, maximum, inclusive)}, "
            f"got {value!r}"
        )
    object.__setattr__(config, name, float(value))


def check_optional_float(config: Any, name: str, **bounds: Any) -> None:
    """Like `check_float`, with None allowed."""
    if getattr(config, name) is not None:
        check_float(config, name, **bounds)


def check_bool(config: Any, name: str) -> None:
    """``config.name`` must be a bool."""
    value = getattr(config, name)
    if not isinstance(value, bool):
        raise TypeError(f"{_where(config, name)}: expected True or False, got {value!r}")


def check_choice(config: Any, name: str, choices: Iterable[Any]) -> None:
    """``config.name`` must be one of ``choices``."""
    choices = tuple(choices)
    value = getattr(config, name)
    if value not in choices:
        raise ValueError(f"{_where(config, name)}: expected one of {choices}, got {value!r}")


def _plain(value: Any) -> Any:
    """JSON types: tuples become lists, nested dataclasses dicts."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


@dataclasses.dataclass(frozen=True)
class StrictConfig:
    """Base of the project's frozen configs: strict (de)serialisation and `replace`."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The config's fields, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def _refuse_unknown(cls, keys: Iterable[str]) -> None:
        known = cls.field_names()
        unknown = sorted(set(keys) - set(known))
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown keys {unknown}; valid keys: {sorted(known)}")

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain JSON types (tuples as lists)."""
        return _plain(self)

    def differing_fields(self, recorded: Mapping[str, Any]) -> list[str]:
        """The keys (sorted) where ``recorded`` (a saved `to_dict`, e.g. a collection's
        ``collect_config.json``) differs from this config; empty when the two are the same."""
        mine = self.to_dict()
        return sorted(k for k in set(mine) | set(recorded) if mine.get(k) != recorded.get(k))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Rebuild from `to_dict`'s output; unknown keys are an error, never ignored.

        Subclasses whose fields are tuples or nested configs convert them in ``__post_init__``.
        """
        if not isinstance(data, Mapping):
            raise TypeError(f"{cls.__name__}.from_dict: expected a dict, got {type(data).__name__}")
        cls._refuse_unknown(data)
        return cls(**data)

    def replace(self, **changes: Any) -> Self:
        """A copy with ``changes`` applied (validated again); unknown fields are an error."""
        self._refuse_unknown(changes)
        return dataclasses.replace(self, **changes)
