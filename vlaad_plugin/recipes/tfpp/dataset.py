"""The TF++ recipe's driving data: `DrivingDataset` (safetensors + JSON, never pickle) and the
causal risk of its rows.

Frames are stored every ``store_every`` ticks (default: the frame stride of `DEFAULT_RATES`, 4 Hz
at 20 Hz control, the paper's data rate), so a ``RiskToken`` stepped once per *stored* frame needs
``frame_stride=1`` (`recipes.base.stored_rates`) to see the same frames as a closed-loop token
stepped every tick with the closed loop's frame stride.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file, save_file

from vlaad_plugin._io import atomic_write
from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.windows import history_index

__all__ = [
    "SOURCE_EXPERT",
    "SOURCE_POLICY",
    "DrivingDataset",
    "compute_risk",
    "history_rows",
    "stored_every",
]

_REQUIRED = ("frames", "speed", "command", "waypoints", "target_speed", "episode", "tick")
_OPTIONAL = ("target_point", "risk", "source", "oracle_risk")
SOURCE_EXPERT = 0
SOURCE_POLICY = 1


class DrivingDataset:
    """Column arrays of driving samples (one row per stored tick).

    Columns: ``frames`` (N, S, S, 3) uint8; ``speed`` (N,) m/s; ``command`` (N,) int64;
    ``waypoints`` (N, W, 2) ego frame (x forward, y left, m); ``target_speed`` (N,) m/s;
    ``episode`` (N,) int64 and ``tick`` (N,) int64 (rows of one episode in increasing tick
    order); optional ``target_point`` (N, 2), ``risk`` (N,) float32, ``source`` (N,) int64
    (0 expert demonstration, 1 state visited by a policy, expert-labelled), ``oracle_risk``
    (N,) float32 (`vlaad_plugin.sim.oracle.oracle_risk` of the stored state; diagnosis rows).
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict[str, Any] | None = None) -> None:
        missing = [k for k in _REQUIRED if k not in arrays]
        unknown = sorted(set(arrays) - set(_REQUIRED) - set(_OPTIONAL))
        if missing or unknown:
            raise ValueError(
                f"DrivingDataset expected columns {list(_REQUIRED)} (+ optional "
                f"{list(_OPTIONAL)}); missing {missing}, unknown {unknown}"
            )
        dtypes = {
            "frames": np.uint8,
            "speed": np.float32,
            "command": np.int64,
            "waypoints": np.float32,
            "target_speed": np.float32,
            "episode": np.int64,
            "tick": np.int64,
            "target_point": np.float32,
            "risk": np.float32,
            "source": np.int64,
            "oracle_risk": np.float32,
        }
        self.arrays = {k: np.ascontiguousarray(v, dtype=dtypes[k]) for k, v in arrays.items()}
        n = len(self.arrays["frames"])
        bad = {k: v.shape for k, v in self.arrays.items() if v.shape[:1] != (n,)}
        if bad:
            raise ValueError(f"all columns must have {n} rows (as frames), got shapes {bad}")
        f = self.arrays["frames"]
        if f.ndim != 4 or f.shape[-1] != 3:
            raise ValueError(f"frames must be (N, S, S, 3) uint8, got {f.shape}")
        w = self.arrays["waypoints"]
        if w.ndim != 3 or w.shape[-1] != 2:
            raise ValueError(f"waypoints must be (N, W, 2), got {w.shape}")
        self.meta = dict(meta or {})

    def __len__(self) -> int:
        return len(self.arrays["frames"])

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def __contains__(self, key: str) -> bool:
        return key in self.arrays

    def with_column(self, name: str, values: np.ndarray) -> DrivingDataset:
        """A copy (sharing arrays) with one column added or replaced."""
        return DrivingDataset({**self.arrays, name: values}, self.meta)

    def subset(self, index: np.ndarray) -> DrivingDataset:
        return DrivingDataset({k: v[index] for k, v in self.arrays.items()}, self.meta)

    @staticmethod
    def concat(datasets: Iterable[DrivingDataset]) -> DrivingDataset:
        """Concatenate; episode ids are offset so they stay unique."""
        datasets = [d for d in datasets if len(d)]
        if not datasets:
            raise ValueError("concat expected at least one non-empty dataset, got none")
        keys = set(datasets[0].arrays)
        if any(set(d.arrays) != keys for d in datasets):
            raise ValueError(
                f"concat expected the same columns, got {[sorted(d.arrays) for d in datasets]}"
            )
        out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        offset = 0
        for d in datasets:
            for k in keys:
                v = d.arrays[k]
                out[k].append(v + offset if k == "episode" else v)
            offset += int(d.arrays["episode"].max()) + 1
        meta = {"parts": [d.meta for d in datasets]}
        return DrivingDataset({k: np.concatenate(v) for k, v in out.items()}, meta)

    def episodes(self) -> list[np.ndarray]:
        """Row indices of each episode, in tick order."""
        ep, tick = self.arrays["episode"], self.arrays["tick"]
        order = np.lexsort((tick, ep))
        splits = np.flatnonzero(np.diff(ep[order])) + 1
        return np.split(order, splits)

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``<path>`` (safetensors) and ``<path>.json`` (metadata), atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda p: save_file(self.arrays, str(p)))
        meta = {"format": "vlaad-driving-dataset", "version": 1, "rows": len(self), **self.meta}
        atomic_write(
            path.with_suffix(path.suffix + ".json"),
            lambda p: p.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n"),
        )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> DrivingDataset:
        path = Path(path)
        meta_path = path.with_suffix(path.suffix + ".json")
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        if meta and meta.get("format") != "vlaad-driving-dataset":
            raise ValueError(
                f"{meta_path} is not a driving dataset (format {meta.get('format')!r})"
            )
        for k in ("format", "version", "rows"):
            meta.pop(k, None)
        return cls(load_file(str(path)), meta)


def stored_every(meta: dict[str, Any]) -> int | None:
    """The common ``store_every`` (ticks between stored rows) of a dataset's metadata, or None
    when it is unknown or differs between the concatenated parts."""
    parts = meta.get("parts")
    if parts:
        values = {stored_every(m) for m in parts}
        return values.pop() if len(values) == 1 else None
    collect = meta.get("collect")
    return int(collect["store_every"]) if isinstance(collect, dict) else None


# ---- risk ------------------------------------------------------------------------------------------
def compute_risk(
    data: DrivingDataset, token, *, batch_episodes: int = 16, rates: Rates = DEFAULT_RATES
) -> np.ndarray:
    """Causal risk per row: a ``RiskToken`` stepped over each episode's frames in tick order.

    Several episodes run as parallel streams of one token (one batched backbone forward per step).
    The risk of row t depends only on frames of the same episode at ticks <= t.

    Returns:
        (N,) float32 probabilities in [0, 1].
    """
    every = stored_every(data.meta)
    stride = getattr(token, "frame_stride", None)
    closed_loop = rates.frame_stride
    if every is not None and stride is not None and every * stride != closed_loop:
        raise ValueError(
            f"rows are stored every {every} ticks, so a token stepped once per row needs "
            f"frame_stride={max(1, closed_loop // every)} to see {rates.frame_hz:g} Hz frames as "
            f"in closed loop ({rates.control_hz:g} Hz ticks, stride {closed_loop}); got "
            f"frame_stride={stride}"
        )
    if len(data) == 0:
        return np.zeros(0, dtype=np.float32)
    risk = np.zeros(len(data), dtype=np.float32)
    frames = data["frames"]
    episodes = data.episodes()
    for start in range(0, len(episodes), batch_episodes):
        group = episodes[start : start + batch_episodes]
        token.reset()
        length = max(len(g) for g in group)
        for t in range(length):
            # Streams: one per episode in the group; finished episodes repeat their last frame
            # (their outputs are ignored) so stream indices stay fixed.
            rows = np.array([g[min(t, len(g) - 1)] for g in group])
            probs = np.asarray(token.step(frames[rows]), dtype=np.float32).reshape(-1)
            for i, g in enumerate(group):
                if t < len(g):
                    risk[g[t]] = probs[i]
    return risk


def history_rows(data: DrivingDataset, risk: np.ndarray, length: int) -> np.ndarray:
    """``(N,)`` risk per row -> ``(N, length)``: each row's last ``length`` risks of its own
    episode in tick order, oldest first (`vlaad_plugin.windows.history_index`; before the
    episode's first row, its first value). Causal: row t reads rows of its episode at ticks <= t.
    """
    risk = np.asarray(risk, dtype=np.float32).reshape(-1)
    if risk.shape != (len(data),):
        raise ValueError(f"risk must be (N,) = ({len(data)},), got {risk.shape}")
    return risk[history_index(data.episodes(), length)]  # (N, length)
