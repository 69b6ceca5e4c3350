"""Imitation learning for the TF++-style policy: demonstrations, pre-training and 5-epoch fine-tuning.

The recipe (paper, appendix "Downstream Integration"): pre-train by behaviour cloning on the
privileged expert's demonstrations -> the *pretrained checkpoint*; then fine-tune it for **5
epochs at lr 1e-4** with all other hyperparameters unchanged, either with the risk token (policy
patched by :func:`vlaad_plugin.adapters.tfpp.inject_risk`, risk computed causally by a
``RiskToken`` over each episode's frames) or without it (the "fine-tuned w/o VLAAD" control).
The fine-tuning data are expert demonstrations plus DAgger-style states visited by the pretrained
policy and labelled by the expert's ``plan``.

Datasets are stored as safetensors (arrays) + JSON (metadata); never pickle. Frames are stored
every ``store_every`` ticks (default 5: 4 Hz at 20 Hz control, the paper's data rate), so a
``RiskToken`` stepped once per *stored* frame needs ``frame_stride=1`` to see the same frames as a
closed-loop token stepped every 20 Hz tick with ``frame_stride=5``.

Unlike TF++'s train script (whose ``--continue_epoch`` default makes a resumed 5-epoch run do
nothing), :func:`train_bc` counts the optimiser steps it actually took and raises if they differ
from ``epochs * batches_per_epoch``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write

__all__ = [
    "TrainConfig",
    "TrainResult",
    "DrivingDataset",
    "train_bc",
    "pretrain",
    "finetune",
    "compute_risk",
    "CollectConfig",
    "collect_demonstrations",
    "collect_policy_states",
    "navigation_command",
    "default_expert",
]

_REQUIRED = ("frames", "speed", "command", "waypoints", "target_speed", "episode", "tick")
_OPTIONAL = ("target_point", "risk", "source")
SOURCE_EXPERT = 0
SOURCE_POLICY = 1


@dataclass(frozen=True)
class TrainConfig:
    """Behaviour-cloning hyperparameters, shared by pre-training and fine-tuning.

    Attributes:
        lr: AdamW learning rate for pre-training (fine-tuning overrides it with 1e-4).
        batch_size: samples per optimiser step.
        weight_decay: AdamW weight decay.
        amsgrad: AdamW's amsgrad flag (TF++ uses it).
        grad_clip: max gradient norm (0 disables clipping).
        seed: shuffling seed.
    """

    lr: float = 3e-4
    batch_size: int = 32
    weight_decay: float = 0.01
    amsgrad: bool = True
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.lr, int | float) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"TrainConfig.lr must be a finite number > 0, got {self.lr!r}")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int):
            raise TypeError(f"TrainConfig.batch_size must be an int, got {self.batch_size!r}")
        if self.batch_size < 1:
            raise ValueError(f"TrainConfig.batch_size must be >= 1, got {self.batch_size}")
        if not self.weight_decay >= 0:
            raise ValueError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if not self.grad_clip >= 0:
            raise ValueError(f"TrainConfig.grad_clip must be >= 0, got {self.grad_clip}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"TrainConfig got unknown keys {unknown}; valid keys: {sorted(known)}")
        return cls(**data)


@dataclass
class TrainResult:
    """What a training run did: per-epoch records and the optimiser steps actually taken."""

    history: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0
    expected_steps: int = 0
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def epochs(self) -> int:
        return len(self.history)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class DrivingDataset:
    """Column arrays of driving samples (one row per stored tick).

    Columns: ``frames`` (N, S, S, 3) uint8; ``speed`` (N,) m/s; ``command`` (N,) int64;
    ``waypoints`` (N, W, 2) ego frame (x forward, y left, m); ``target_speed`` (N,) m/s;
    ``episode`` (N,) int64 and ``tick`` (N,) int64 (rows of one episode in increasing tick
    order); optional ``target_point`` (N, 2), ``risk`` (N,) float32, ``source`` (N,) int64
    (0 expert demonstration, 1 state visited by a policy, expert-labelled).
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
        from safetensors.numpy import save_file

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
        from safetensors.numpy import load_file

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


TICKS_PER_FRAME = 5  # 20 Hz control ticks, 4 Hz frames: the closed-loop RiskToken's frame_stride


def _stored_every(meta: dict[str, Any]) -> int | None:
    """The common ``store_every`` of a dataset (None when unknown)."""
    parts = meta.get("parts")
    if parts:
        values = {_stored_every(m) for m in parts}
        return values.pop() if len(values) == 1 else None
    collect = meta.get("collect")
    return int(collect["store_every"]) if isinstance(collect, dict) else None


# ---- risk ------------------------------------------------------------------------------------------
def compute_risk(data: DrivingDataset, token, *, batch_episodes: int = 16) -> np.ndarray:
    """Causal risk per row: a ``RiskToken`` stepped over each episode's frames in tick order.

    Several episodes run as parallel streams of one token (one batched backbone forward per step).
    The risk of row t depends only on frames of the same episode at ticks <= t.

    Returns:
        (N,) float32 probabilities in [0, 1].
    """
    stored_every = _stored_every(data.meta)
    stride = getattr(token, "frame_stride", None)
    if stored_every is not None and stride is not None and stored_every * stride != TICKS_PER_FRAME:
        raise ValueError(
            f"rows are stored every {stored_every} ticks, so a token stepped once per row needs "
            f"frame_stride={max(1, TICKS_PER_FRAME // stored_every)} to see 4 Hz frames as in closed "
            f"loop (20 Hz ticks, stride {TICKS_PER_FRAME}); got frame_stride={stride}"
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


# ---- training ----------------------------------------------------------------------------------------
def train_bc(
    policy,
    data: DrivingDataset,
    *,
    epochs: int,
    config: TrainConfig | None = None,
    lr: float | None = None,
    risk: np.ndarray | None = None,
    log: Callable[[str], None] | None = print,
    parallel=None,
) -> TrainResult:
    """Behaviour cloning (L1 waypoints + weighted CE speed classes) with AdamW, in place.

    Args:
        policy: a ``TFPPStylePolicy`` (risk-injected iff ``risk`` is given).
        data: the samples; waypoint count must match ``policy.config.num_waypoints``.
        epochs: full passes over ``data`` (>= 1); every one is run, and counted.
        config: hyperparameters (default ``TrainConfig()``); ``lr`` overrides ``config.lr``.
        risk: (N,) risk per row for a risk-injected policy.
        log: called with one line per epoch (None: silent).
        parallel: optional data-parallel hooks (None: one process, unchanged behaviour), e.g.
            ``vlaad_plugin.distributed.ddp_policy.RowShardedDDP``: ``setup(policy)`` returns the
            module to run forward (a DDP wrapper), ``rows(idx)`` this process's rows of the
            global batch ``idx``, ``loss(policy, out, waypoints, speed_class, idx, rows)`` the
            loss to back-propagate and the global batch's parts, ``teardown(policy)``.

    Returns:
        A :class:`TrainResult` with per-epoch mean loss / l1 / ce / seconds / steps.
    """
    import torch

    from vlaad_plugin.adapters.tfpp import is_risk_injected

    config = config or TrainConfig()
    if lr is not None:
        config = dataclasses.replace(config, lr=lr)
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise ValueError(f"epochs must be an int >= 1, got {epochs!r}")
    n = len(data)
    if n == 0:
        raise ValueError("train_bc expected a non-empty dataset, got 0 rows")
    pc = policy.config
    if data["waypoints"].shape[1] != pc.num_waypoints:
        raise ValueError(
            f"dataset has {data['waypoints'].shape[1]} waypoints per row but the policy predicts "
            f"{pc.num_waypoints} — collect with horizon/every matching num_waypoints"
        )
    if data["frames"].shape[1:3] != (pc.image_size, pc.image_size):
        raise ValueError(
            f"dataset frames are {data['frames'].shape[1:3]} but the policy expects "
            f"{(pc.image_size, pc.image_size)} — collect with frame_size={pc.image_size}"
        )
    injected = is_risk_injected(policy)
    if injected and risk is None:
        raise ValueError("the policy is risk-injected: pass risk= (N,) or use finetune(token=...)")
    if risk is not None:
        if not injected:
            raise ValueError("risk given but the policy has no risk input: apply inject_risk first")
        risk = np.asarray(risk, dtype=np.float32).reshape(-1)
        if risk.shape != (n,):
            raise ValueError(f"risk must be (N,) = ({n},), got {risk.shape}")
    if pc.use_target_point and "target_point" not in data:
        raise ValueError(
            "policy.config.use_target_point is True but the dataset has no target_point"
        )

    device = next(policy.parameters()).device
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=config.lr, weight_decay=config.weight_decay, amsgrad=config.amsgrad
    )
    batches_per_epoch = math.ceil(n / config.batch_size)
    result = TrainResult(expected_steps=epochs * batches_per_epoch, config=config.to_dict())
    gen = np.random.default_rng(config.seed)
    cls_targets = policy.speed_to_class(torch.from_numpy(data["target_speed"])).cpu()
    model = parallel.setup(policy) if parallel is not None else policy
    policy.train()
    for epoch in range(epochs):
        t0 = time.perf_counter()
        order = gen.permutation(n)
        sums = {"loss": 0.0, "l1": 0.0, "ce": 0.0}
        steps = 0
        for b in range(batches_per_epoch):
            idx = np.sort(order[b * config.batch_size : (b + 1) * config.batch_size])
            rows = parallel.rows(idx) if parallel is not None else idx  # this process's rows
            image = torch.from_numpy(data["frames"][rows]).to(device)
            speed = torch.from_numpy(data["speed"][rows]).to(device)
            command = torch.from_numpy(data["command"][rows]).to(device)
            tp = (
                torch.from_numpy(data["target_point"][rows]).to(device)
                if pc.use_target_point
                else None
            )
            kwargs = {"risk": torch.from_numpy(risk[rows]).to(device)} if injected else {}
            out = model(image, speed, command, tp, **kwargs)
            waypoints = torch.from_numpy(data["waypoints"][rows])
            if parallel is None:
                loss, parts = policy.loss(out, waypoints, cls_targets[rows])
            else:
                loss, parts = parallel.loss(policy, out, waypoints, cls_targets, idx, rows)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip)
            optimizer.step()
            steps += 1
            for k in sums:
                sums[k] += parts[k] * len(idx)
        result.steps += steps
        record = {k: v / n for k, v in sums.items()}
        record.update(epoch=epoch + 1, steps=steps, seconds=time.perf_counter() - t0)
        result.history.append(record)
        if log is not None:
            log(
                f"epoch {epoch + 1}/{epochs}: loss {record['loss']:.4f} (l1 {record['l1']:.4f}, "
                f"ce {record['ce']:.4f}) {steps} steps {record['seconds']:.2f}s"
            )
    if parallel is not None:
        parallel.teardown(policy)
    policy.eval()
    if result.steps != result.expected_steps or result.epochs != epochs:
        raise RuntimeError(
            f"training ran {result.epochs} epochs / {result.steps} steps, expected {epochs} / "
            f"{result.expected_steps}"
        )
    return result


def pretrain(
    data: DrivingDataset,
    policy_config=None,
    *,
    epochs: int = 30,
    config: TrainConfig | None = None,
    seed: int = 0,
    log: Callable[[str], None] | None = print,
    parallel=None,
):
    """Train a fresh ``TFPPStylePolicy`` by behaviour cloning -> the pretrained checkpoint.

    The hyperparameters are recorded in ``policy.metadata["train_config"]`` (saved by
    ``save_pretrained``) so :func:`finetune` reuses them with only the learning rate changed.

    Returns:
        ``(policy, TrainResult)``.
    """
    from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy

    if policy_config is None:
        frame = int(data["frames"].shape[1])
        policy_config = TFPPConfig.default(
            image_size=frame, num_waypoints=int(data["waypoints"].shape[1])
        )
    config = config or TrainConfig(seed=seed)
    policy = TFPPStylePolicy(policy_config, seed=seed)
    result = train_bc(policy, data, epochs=epochs, config=config, log=log, parallel=parallel)
    policy.metadata = {
        "train_config": config.to_dict(),
        "pretrain": {"epochs": epochs, "steps": result.steps, "rows": len(data), "seed": seed},
    }
    return policy, result


def finetune(
    policy,
    data: DrivingDataset,
    epochs: int = 5,
    lr: float = 1e-4,
    token=None,
    *,
    risk: np.ndarray | None = None,
    config: TrainConfig | None = None,
    copy_policy: bool = True,
    log: Callable[[str], None] | None = print,
    parallel=None,
):
    """Fine-tune a pretrained policy for ``epochs`` (5) at ``lr`` (1e-4), other settings unchanged.

    Args:
        policy: the pretrained ``TFPPStylePolicy`` (patched or not).
        data: fine-tuning rows (expert demonstrations + expert-relabelled policy states).
        epochs: 5 in the paper.
        lr: 1e-4 in the paper.
        token: a ``RiskToken``: the policy is patched with ``inject_risk`` (if not already) and
            the risk of every row is computed causally with ``compute_risk(data, token)``.
            ``None`` (and no ``risk``) gives the "fine-tuned w/o VLAAD" control.
        risk: precomputed (N,) risk instead of ``token`` (e.g. ``data["risk"]``).
        config: hyperparameters; default: the ones the pretrained checkpoint recorded in
            ``policy.metadata["train_config"]``, else ``TrainConfig()``.
        copy_policy: train a deep copy (default) so the pretrained policy stays untouched.
        log: per-epoch log line sink.
        parallel: data-parallel hooks passed to :func:`train_bc` (None: one process).

    Returns:
        ``(policy, TrainResult)``; ``result.steps == epochs * ceil(N / batch_size)`` is checked.
    """
    from vlaad_plugin.adapters.tfpp import inject_risk, is_risk_injected

    if token is not None and risk is not None:
        raise ValueError("pass either token= or risk=, not both")
    if config is None:
        recorded = getattr(policy, "metadata", {}).get("train_config")
        config = TrainConfig.from_dict(recorded) if recorded else TrainConfig()
    if copy_policy:
        policy = copy.deepcopy(policy)
    with_risk = token is not None or risk is not None
    if with_risk and not is_risk_injected(policy):
        policy = inject_risk(policy, inplace=True)
    if not with_risk and is_risk_injected(policy):
        raise ValueError(
            "the policy is risk-injected but no token/risk was given; the w/o-VLAAD control "
            "fine-tunes the unpatched pretrained policy"
        )
    if token is not None:
        t0 = time.perf_counter()
        risk = compute_risk(data, token)
        if log is not None:
            log(f"risk computed causally for {len(data)} rows in {time.perf_counter() - t0:.2f}s")
    result = train_bc(
        policy, data, epochs=epochs, config=config, lr=lr, risk=risk, log=log, parallel=parallel
    )
    meta = dict(getattr(policy, "metadata", {}))
    meta["finetune"] = {
        "epochs": epochs,
        "lr": lr,
        "steps": result.steps,
        "rows": len(data),
        "with_risk": with_risk,
    }
    policy.metadata = meta
    return policy, result


# ---- collection --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollectConfig:
    """How demonstrations / DAgger states are recorded.

    Attributes:
        scenario: a ``vlaad_plugin.sim.SCENARIOS`` key.
        variants: scenario variants cycled over episodes.
        episodes: episodes to run.
        seed: episode ``e`` resets with seed ``seed + e``.
        num_waypoints: waypoint labels per row (must equal the policy's ``num_waypoints``).
        waypoint_every: ticks between waypoint labels (5 ticks = 0.25 s at 20 Hz, as TF++).
        store_every: a row is stored every ``store_every`` ticks (5: 4 Hz frames).
        max_ticks: ticks per episode at most (None: the scenario's duration).
        frame_size: rendered frame side (the policy's ``image_size``).
        control_hz: control ticks per second.
    """

    scenario: str = "highway"
    variants: tuple[int, ...] = (0,)
    episodes: int = 4
    seed: int = 0
    num_waypoints: int = 8
    waypoint_every: int = 5
    store_every: int = 5
    max_ticks: int | None = None
    frame_size: int = 128
    control_hz: int = 20

    def __post_init__(self) -> None:
        if isinstance(self.variants, list):
            object.__setattr__(self, "variants", tuple(self.variants))
        if not self.variants:
            raise ValueError("CollectConfig.variants must be non-empty, got ()")
        for name in ("episodes", "num_waypoints", "waypoint_every", "store_every", "frame_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"CollectConfig.{name} must be an int >= 1, got {v!r}")
        if self.max_ticks is not None and (
            not isinstance(self.max_ticks, int) or self.max_ticks < 1
        ):
            raise ValueError(
                f"CollectConfig.max_ticks must be None or an int >= 1, got {self.max_ticks!r}"
            )

    @property
    def horizon_ticks(self) -> int:
        return self.num_waypoints * self.waypoint_every

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["variants"] = list(self.variants)
        return d


def navigation_command(env) -> int:
    """The TF++-style navigation command of the ego: 0 follow the road, ``1 + i`` for the
    scenario's i-th ego destination (intersection / roundabout exits), constant per episode."""
    spec = getattr(env, "spec_info", None)
    dests = tuple(getattr(spec, "ego_destinations", None) or ())
    dest = getattr(env.unwrapped.vehicle, "vlaad_destination", None)
    if not dests or dest is None:
        return 0
    return 1 + dests.index(dest)


def _plan_labels(expert, env, config: CollectConfig) -> tuple[np.ndarray, float]:
    """Expert plan -> (W, 2) float32 ego-frame waypoints, target speed (m/s)."""
    if hasattr(expert, "label"):  # PrivilegedExpert: waypoints + target speed from one rollout
        out = expert.label(env, horizon_ticks=config.horizon_ticks, every=config.waypoint_every)
    else:
        out = expert.plan(env, config.horizon_ticks, every=config.waypoint_every)
    if isinstance(out, dict):
        wp, ts = out["waypoints"], out["target_speed"]
    elif hasattr(out, "waypoints"):
        wp, ts = out.waypoints, out.target_speed
    else:
        wp, ts = out
    wp = np.asarray(wp, dtype=np.float32).reshape(-1, 2)
    n = config.num_waypoints
    if len(wp) == 0:
        wp = np.zeros((1, 2), dtype=np.float32)
    if len(wp) < n:  # the rollout ended early (crash / time limit): hold the last position
        wp = np.concatenate([wp, np.repeat(wp[-1:], n - len(wp), axis=0)])
    return wp[:n], float(ts)


def default_expert():
    """The privileged expert of ``vlaad_plugin.policies.expert``."""
    from vlaad_plugin.policies import expert as expert_module

    return expert_module.PrivilegedExpert()


_COLUMNS = ("frames", "speed", "command", "waypoints", "target_speed", "episode", "tick")


def _run_episode(config: CollectConfig, e: int, expert, agent=None, beta: float = 0.0):
    """One episode: the expert (``agent=None``) or a ``TFPPAgent`` drives; the expert labels.

    Returns ``(columns, crashed)`` with lists per column for the stored ticks.
    """
    from vlaad_plugin.sim.env import make_env, render_frame

    cols: dict[str, list] = {k: [] for k in _COLUMNS}
    rng = np.random.default_rng([config.seed, e, 104729])  # DAgger mixing, per episode
    crashed = False
    env = make_env(
        config.scenario,
        variant=config.variants[e % len(config.variants)],
        frame_size=config.frame_size,
        control_hz=config.control_hz,
        simulation_hz=config.control_hz,
    )
    try:
        env.reset(seed=config.seed + e)
        if hasattr(expert, "reset"):
            expert.reset()
        if agent is not None:
            agent.reset()
        command = navigation_command(env)
        limit = config.max_ticks or int(round(env.duration_s * config.control_hz))
        for tick in range(limit):
            store = tick % config.store_every == 0
            # The agent needs a frame every tick; the expert only where a row is stored.
            frame = render_frame(env) if (store or agent is not None) else None
            if store:
                wp, ts = _plan_labels(expert, env, config)
                cols["frames"].append(frame)
                cols["speed"].append(float(env.unwrapped.vehicle.speed))
                cols["command"].append(command)
                cols["waypoints"].append(wp)
                cols["target_speed"].append(ts)
                cols["episode"].append(e)
                cols["tick"].append(tick)
            if agent is None:
                action = expert.act(env)
            else:
                action = agent.act(frame, float(env.unwrapped.vehicle.speed), command)
                if beta > 0 and rng.random() < beta:
                    action = expert.act(env)
            _, _, terminated, truncated, info = env.step(action)
            crashed = crashed or bool(info.get("crashed"))
            if terminated or truncated:
                break
    finally:
        env.close()
    return cols, crashed


def _episode_task(task: dict[str, Any]):
    """Worker entry point (module level so a spawned process can import it)."""
    import torch

    torch.set_num_threads(1)
    config = CollectConfig(**task["config"])
    expert = task["expert"] if task["expert"] is not None else default_expert()
    agent = None
    if task["policy"] is not None:
        from vlaad_plugin.policies.controller import ControllerConfig, TFPPAgent, WaypointController
        from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy

        policy = TFPPStylePolicy(TFPPConfig.from_dict(task["policy"]["config"]))
        policy.load_state_dict(task["policy"]["state"], strict=True)
        controller = WaypointController(ControllerConfig(**task["controller"]))
        agent = TFPPAgent(policy, controller=controller)
    return _run_episode(config, task["episode"], expert, agent, task["beta"])


def _collect(
    config: CollectConfig,
    *,
    expert,
    policy=None,
    token=None,
    controller=None,
    beta: float = 0.0,
    workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> DrivingDataset:
    t_start = time.perf_counter()
    source = SOURCE_EXPERT if policy is None else SOURCE_POLICY
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if workers == 1 or config.episodes == 1:
        agent = None
        if policy is not None:
            from vlaad_plugin.policies.controller import TFPPAgent

            agent = TFPPAgent(policy, controller=controller, token=token)
        expert = expert if expert is not None else default_expert()
        results = [_run_episode(config, e, expert, agent, beta) for e in range(config.episodes)]
    else:
        from vlaad_plugin.adapters.tfpp import is_risk_injected

        if token is not None or (policy is not None and is_risk_injected(policy)):
            raise ValueError(
                "workers > 1 drives unpatched policies only (a RiskToken cannot be shared across "
                "processes); use workers=1 for a risk-injected policy"
            )
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        from vlaad_plugin.policies.controller import WaypointController

        ship = None
        if policy is not None:
            ship = {
                "config": policy.config.to_dict(),
                "state": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
            }
        ctrl = dataclasses.asdict((controller or WaypointController()).config)
        tasks = [
            {
                "config": config.to_dict(),
                "episode": e,
                "expert": expert,
                "policy": ship,
                "controller": ctrl,
                "beta": beta,
            }
            for e in range(config.episodes)
        ]
        ctx = mp.get_context("spawn")  # no fork of a process holding torch / pygame state
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            results = list(pool.map(_episode_task, tasks))  # episode order kept
    cols: dict[str, list] = {k: [] for k in _COLUMNS}
    for episode_cols, _ in results:
        for k in _COLUMNS:
            cols[k].extend(episode_cols[k])
    crashes = sum(bool(c) for _, c in results)
    n = len(cols["frames"])
    if n == 0:
        raise RuntimeError("collection stored no rows (max_ticks too small?)")
    arrays = {
        k: np.stack(v) if k in ("frames", "waypoints") else np.asarray(v) for k, v in cols.items()
    }
    arrays["source"] = np.full(n, source, dtype=np.int64)
    meta = {
        "collect": config.to_dict(),
        "source": "expert" if source == SOURCE_EXPERT else "policy",
        "crashed_episodes": crashes,
        "beta": beta,
    }
    if log is not None:
        log(
            f"collected {n} rows from {config.episodes} {config.scenario} episodes "
            f"({meta['source']} driving, {crashes} crashed) in {time.perf_counter() - t_start:.1f}s"
            f" with {workers} worker(s)"
        )
    return DrivingDataset(arrays, meta)


def collect_demonstrations(
    config: CollectConfig | None = None,
    *,
    expert=None,
    workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> DrivingDataset:
    """Expert demonstrations: the privileged expert drives; every stored state is labelled with the
    expert's own plan (future ego positions in the ego frame + target speed).

    Episodes are independent (episode ``e`` uses seed ``config.seed + e``), so ``workers > 1``
    runs them in spawned worker processes with identical results.
    """
    return _collect(config or CollectConfig(), expert=expert, workers=workers, log=log)


def collect_policy_states(
    policy,
    config: CollectConfig | None = None,
    *,
    expert=None,
    token=None,
    controller=None,
    beta: float = 0.0,
    workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> DrivingDataset:
    """DAgger-style states: the policy (through ``TFPPAgent``) drives, the expert labels.

    Args:
        policy: the pretrained ``TFPPStylePolicy`` (risk-injected iff ``token`` is given).
        config: episodes / scenario / label settings (use seeds disjoint from evaluation).
        expert: the labelling expert (default: ``PrivilegedExpert()``).
        token: ``RiskToken`` for a risk-injected driving policy (``workers`` must be 1).
        controller: ``WaypointController`` for the agent.
        beta: probability per tick of executing the expert's action instead (DAgger's mixing).
        workers: worker processes (episodes in parallel; same rows as ``workers=1``).
        log: one summary line (None: silent).
    """
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    return _collect(
        config or CollectConfig(),
        expert=expert,
        policy=policy,
        token=token,
        controller=controller,
        beta=beta,
        workers=workers,
        log=log,
    )
