"""Input checks shared by the scorer, RiskToken and the ONNX backend (numpy only, no torch)."""

from __future__ import annotations

from typing import Any

import numpy as np

from vlaad_plugin.strict import check_float

__all__ = ["check_number", "check_uint8_frames", "describe"]


def check_number(config: Any, name: str, **bounds: Any) -> None:
    """`vlaad_plugin.strict.check_float` that keeps the value's own type (int stays int).

    For fields that reach a stored file or a hash through ``to_dict()`` (a dataset's config, a
    checkpoint's config.json): a user's ``4`` must not silently become ``4.0`` there.
    """
    value = getattr(config, name)
    check_float(config, name, **bounds)
    object.__setattr__(config, name, value)


def describe(array: Any) -> str:
    """A short description of an array-like for error messages: dtype, shape, range."""
    dtype = getattr(array, "dtype", type(array).__name__)
    shape = tuple(getattr(array, "shape", ()))
    text = f"{dtype} array of shape {shape}"
    try:
        values = np.asarray(array.detach().cpu() if hasattr(array, "detach") else array)
        if values.size and np.issubdtype(values.dtype, np.number):
            text += f" with values in [{values.min():.3g}, {values.max():.3g}]"
    except (TypeError, ValueError):
        pass
    return text


def _dtype_name(array: Any) -> str:
    return str(getattr(array, "dtype", type(array).__name__)).replace("torch.", "")


def check_uint8_frames(frames: Any, ranks: tuple[int, ...], what: str, layout: str) -> None:
    """Raise TypeError/ValueError unless `frames` is a uint8 array of an allowed rank ending in 3.

    Args:
        frames: numpy array or torch tensor.
        ranks: accepted numbers of dimensions.
        what: the argument's name for messages ("frame", "clips", ...).
        layout: the expected layout for messages, e.g. "(B, K, H, W, 3)".
    """
    if not hasattr(frames, "shape") or not hasattr(frames, "dtype"):
        raise TypeError(
            f"{what} must be a numpy array or torch tensor {layout} uint8, got {type(frames).__name__}"
        )
    dtype = _dtype_name(frames)
    if dtype != "uint8":
        hint = ""
        if "float" in dtype:
            values = np.asarray(
                frames.detach().cpu() if hasattr(frames, "detach") else frames, dtype=np.float64
            )
            if values.size and not np.isfinite(values).all():
                hint = " (it contains NaN/inf)"
            elif values.size and values.min() >= 0 and values.max() <= 1:
                hint = " in [0, 1] — already normalised? pass the raw uint8 RGB frames"
            else:
                hint = " — convert with .astype(np.uint8) only if these are 0..255 RGB values"
        raise TypeError(f"{what} must be {layout} uint8 RGB; got {dtype}{hint}")
    shape = tuple(frames.shape)
    if len(shape) not in ranks:
        raise ValueError(
            f"{what} must be {layout} uint8 RGB; got shape {shape} ({len(shape)} dims)"
        )
    if shape[-1] != 3:
        hint = (
            " — channels-first? expected channels last"
            if len(shape) >= 3 and shape[-3] == 3
            else ""
        )
        raise ValueError(f"{what} must have 3 channels last {layout}; got shape {shape}{hint}")
    if shape[-2] < 1 or shape[-3] < 1:
        raise ValueError(f"{what} must have a non-empty image {layout}; got shape {shape}")
