"""The LeRobot recipe's training: behaviour cloning and the five-epoch fine-tune of ACT / Diffusion.

A custom loop rather than ``lerobot-train``: that script replaces the checkpoint's normalisation
stats with the dataset's, which would silently change a pretrained policy (NOTES.md). Here the
pretrained pipelines are kept, only the risk's stats are appended.

The same function gives both arms of the paper's comparison from one dataset written *with* risk
(:func:`vlaad_plugin.recipes.lerobot.data.write_lerobot_dataset` ``with_risk=True``):

* ``with_risk=True``: inject the token (``vlaad_plugin.adapters.lerobot``), fine-tune on
  ``observation.state`` including the risk;
* ``with_risk=False``: the "fine-tuned w/o VLAAD" control — the risk column is dropped, same
  optimiser, data order and number of steps.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaad_plugin.adapters import lerobot as adapter
from vlaad_plugin.strict import StrictConfig, check_float, check_int, check_optional_int

__all__ = [
    "FinetuneConfig",
    "RowInputs",
    "TrainResult",
    "finetune",
    "make_processors",
    "open_dataset",
    "prepare_row",
    "save_policy",
    "train_policy",
]

OBS_STATE = "observation.state"


@dataclass(frozen=True)
class FinetuneConfig(StrictConfig):
    """Optimisation settings (defaults: the paper's fine-tune, 5 epochs at lr 1e-4).

    Attributes:
        epochs: full passes over the dataset (>= 1; never silently zero).
        lr: learning rate for every parameter group (> 0).
        batch_size: samples per step (>= 1).
        weight_decay: ``None`` takes the policy's own preset (ACT 1e-4, Diffusion 1e-6).
        grad_clip_norm: max gradient norm (> 0; LeRobot's default 10).
        seed: seeds the data order and the policy's stochastic parts.
        max_steps_per_epoch: cap on batches per epoch (``None``: the whole dataset) — for smoke
            runs only.
        sample_every: train on the frames whose index in their episode is a multiple of this
            (1: every frame). A policy queried every k ticks (ACT with ``n_action_steps`` k) learns
            from exactly its query states, while its action chunks keep the dataset's full rate.
        device: torch device string.
    """

    epochs: int = 5
    lr: float = 1e-4
    batch_size: int = 8
    weight_decay: float | None = None
    grad_clip_norm: float = 10.0
    seed: int = 0
    max_steps_per_epoch: int | None = None
    sample_every: int = 1
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "sample_every"):
            check_int(self, name, minimum=1)
        check_int(self, "seed", minimum=0)
        check_float(self, "lr", minimum=0.0, maximum=1.0, inclusive=False)
        if self.weight_decay is not None:
            check_float(self, "weight_decay", minimum=0.0)
            if self.weight_decay >= 1:
                raise ValueError(
                    "FinetuneConfig.weight_decay: expected None or a number in [0, 1), got "
                    f"{self.weight_decay!r}"
                )
        check_float(self, "grad_clip_norm", minimum=0.0, inclusive=False)
        check_optional_int(self, "max_steps_per_epoch", minimum=1)


@dataclass
class TrainResult:
    """What a training run produced."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    epoch_losses: list[float] = field(default_factory=list)
    epoch_seconds: list[float] = field(default_factory=list)
    steps: int = 0
    with_risk: bool = False


def open_dataset(dataset: Any, policy_config: Any) -> Any:
    """Re-open a local ``LeRobotDataset`` with the policy's ``delta_timestamps`` (action chunks,
    observation history)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if isinstance(dataset, str | Path):
        meta_ds = LeRobotDataset("local", root=Path(dataset), video_backend="pyav")
    else:
        meta_ds = dataset
    delta = resolve_delta_timestamps(policy_config, meta_ds.meta)
    return LeRobotDataset(
        meta_ds.repo_id, root=meta_ds.root, delta_timestamps=delta, video_backend="pyav"
    )


def _dataset_has_risk(ds: Any) -> bool:
    names = ds.meta.features[OBS_STATE].get("names") or []
    return bool(names) and names[-1] == "risk"


def _risk_stats_from_meta(ds: Any) -> dict[str, float]:
    st = ds.meta.stats[OBS_STATE]
    out = {}
    for k, v in st.items():
        arr = np.asarray(v, dtype=np.float64).reshape(-1)
        if k != "count" and arr.size == len(ds.meta.features[OBS_STATE]["names"]):
            out[k] = float(arr[-1])
    out["std"] = max(out.get("std", 1.0), adapter.MIN_RISK_STD)
    for lo, hi in (("min", "max"), ("q01", "q99"), ("q10", "q90")):
        if lo in out and hi in out:
            out[hi] = max(out[hi], out[lo] + adapter.MIN_RISK_STD)
    return out


def make_processors(policy: Any, dataset: Any) -> tuple[Any, Any]:
    """Fresh LeRobot pipelines for a policy trained from scratch, with the dataset's stats
    (the risk column, if any, dropped: the pretrained policy has no risk)."""
    from lerobot.processor import make_default_pre_post_processors

    stats = {k: dict(v) for k, v in dataset.meta.stats.items()}
    n = policy.config.input_features[OBS_STATE].shape[0]
    if _dataset_has_risk(dataset):
        stats[OBS_STATE] = {
            k: (np.asarray(v)[..., :n] if k != "count" else v) for k, v in stats[OBS_STATE].items()
        }
    return make_default_pre_post_processors(policy.config, stats)


def _optimizer(policy: Any, cfg: FinetuneConfig) -> torch.optim.Optimizer:
    preset = policy.config.get_optimizer_preset()
    wd = preset.weight_decay if cfg.weight_decay is None else cfg.weight_decay
    params = [p for p in policy.parameters() if p.requires_grad]
    betas = tuple(getattr(preset, "betas", (0.9, 0.999)))
    eps = float(getattr(preset, "eps", 1e-8))
    return torch.optim.AdamW(params, lr=cfg.lr, betas=betas, eps=eps, weight_decay=wd)


def train_policy(
    policy: Any,
    preprocessor: Any,
    postprocessor: Any,
    dataset: Any,
    cfg: FinetuneConfig,
    *,
    drop_risk: bool = False,
    log: Any = None,
    on_step: Any = None,
) -> TrainResult:
    """Behaviour cloning with the policy's own loss (``policy.forward``) for ``cfg.epochs``.

    Args:
        policy: a LeRobot policy (patched or not), trained in place.
        preprocessor: its input pipeline; normalises every batch.
        postprocessor: its output pipeline (returned with the result, unused here).
        dataset: a ``LeRobotDataset`` opened with the policy's delta timestamps
            (:func:`open_dataset`).
        cfg: optimisation settings.
        drop_risk: remove the last ``observation.state`` entry (a dataset written with risk,
            used by a policy without the token).
        log: ``print``-like callable for one line per epoch, or ``None``.
        on_step: called with each optimiser step's loss, or ``None``.
    """
    torch.manual_seed(cfg.seed)  # every row starts from the same random stream (VAE, dropout)
    device = torch.device(cfg.device)
    policy.to(device)
    policy.train()
    if cfg.sample_every > 1:
        frame_index = np.asarray(dataset.hf_dataset["frame_index"]).reshape(-1)  # (N,)
        keep = np.flatnonzero(frame_index % cfg.sample_every == 0)
        dataset = torch.utils.data.Subset(dataset, keep.tolist())
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        shuffle=True,
        drop_last=False,
        num_workers=0,
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    if len(loader) == 0:
        raise ValueError("expected a non-empty dataset, got 0 batches")
    optimizer = _optimizer(policy, cfg)
    result = TrainResult(policy, preprocessor, postprocessor)
    for epoch in range(cfg.epochs):
        start, total, count = time.perf_counter(), 0.0, 0
        for i, batch in enumerate(loader):
            if cfg.max_steps_per_epoch is not None and i >= cfg.max_steps_per_epoch:
                break
            if drop_risk:
                batch = {**batch, OBS_STATE: batch[OBS_STATE][..., :-1]}
            batch = preprocessor(batch)
            loss, _ = policy.forward(batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss {loss.item()} at epoch {epoch} step {i}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip_norm)
            optimizer.step()
            if on_step is not None:
                on_step(float(loss.detach()))
            total, count = total + float(loss.detach()), count + 1
        result.steps += count
        result.epoch_losses.append(total / count)
        result.epoch_seconds.append(time.perf_counter() - start)
        if log is not None:
            log(
                f"epoch {epoch + 1}/{cfg.epochs}: loss {result.epoch_losses[-1]:.4f} "
                f"({count} steps, {result.epoch_seconds[-1]:.2f} s)"
            )
    if result.steps != cfg.epochs * min(len(loader), cfg.max_steps_per_epoch or math.inf):
        raise RuntimeError(f"ran {result.steps} steps, expected every epoch to run")
    policy.eval()
    return result


@dataclass
class RowInputs:
    """What one row trains: the policy (patched for a token row), its pipelines, the dataset and
    whether its risk column is dropped (the control reads the token rows' dataset)."""

    policy: Any
    preprocessor: Any
    postprocessor: Any
    dataset: Any
    drop_risk: bool


def prepare_row(
    policy: Any, preprocessor: Any, postprocessor: Any, dataset: Any, *, with_risk: bool
) -> RowInputs:
    """The inputs of one fine-tuned row from the pretrained policy (not modified) and a dataset
    written with risk: a token row gets `adapters.lerobot.inject_risk` copies (risk stats from
    the dataset), the control plain copies and the risk column dropped."""
    if adapter.is_risk_injected(policy):
        raise ValueError("expected the pretrained policy without the token; got a patched one")
    ds = open_dataset(dataset, policy.config)
    has_risk = _dataset_has_risk(ds)
    n = policy.config.input_features[OBS_STATE].shape[0]
    width = ds.meta.features[OBS_STATE]["shape"][0]
    if width != n + int(has_risk):
        raise ValueError(
            f"dataset observation.state has {width} entries (risk: {has_risk}); the policy expects "
            f"{n} (+1 risk) — was the dataset written with the same STATE_NAMES?"
        )
    if with_risk and not has_risk:
        raise ValueError(
            "with_risk=True needs a dataset written with risk (write_lerobot_dataset(..., "
            "with_risk=True, token=...)); got one without"
        )
    if with_risk:
        trained = adapter.inject_risk(policy)
        pre, post = adapter.inject_risk_processors(
            preprocessor, postprocessor, state_dim=n, stats=_risk_stats_from_meta(ds)
        )
    else:
        trained, pre, post = (copy.deepcopy(x) for x in (policy, preprocessor, postprocessor))
    return RowInputs(trained, pre, post, ds, drop_risk=has_risk and not with_risk)


def finetune(
    policy: Any,
    preprocessor: Any,
    postprocessor: Any,
    dataset: Any,
    cfg: FinetuneConfig | None = None,
    *,
    with_risk: bool = True,
    output_dir: str | Path | None = None,
    log: Any = None,
) -> TrainResult:
    """Five-epoch BC fine-tune of a pretrained ACT / Diffusion policy, with or without the token.

    Args:
        policy: the pretrained (unpatched) policy; not modified (a patched / copied one is trained).
        preprocessor: its pretrained input pipeline (stats are kept; the risk's are appended).
        postprocessor: its output pipeline.
        dataset: a local ``LeRobotDataset`` (or its root) written with risk
            (``write_lerobot_dataset(..., with_risk=True)``).
        cfg: settings; default ``FinetuneConfig()`` = 5 epochs at lr 1e-4.
        with_risk: ``True`` injects the token; ``False`` is the "w/o VLAAD" control.
        output_dir: if given, the result is saved there (``save_policy``).
        log: ``print``-like callable, or ``None``.
    """
    cfg = FinetuneConfig() if cfg is None else cfg
    row = prepare_row(policy, preprocessor, postprocessor, dataset, with_risk=with_risk)
    result = train_policy(
        row.policy,
        row.preprocessor,
        row.postprocessor,
        row.dataset,
        cfg,
        drop_risk=row.drop_risk,
        log=log,
    )
    result.with_risk = with_risk
    if output_dir is not None:
        save_policy(result, output_dir)
    return result


def save_policy(result: TrainResult, directory: str | Path) -> Path:
    """Save a trained policy with its pipelines (patched ones with the risk record), atomically."""
    if adapter.is_risk_injected(result.policy):
        return adapter.save_pretrained(
            result.policy,
            directory,
            preprocessor=result.preprocessor,
            postprocessor=result.postprocessor,
        )

    def fill(tmp: Path) -> None:
        result.policy.save_pretrained(tmp)
        result.preprocessor.save_pretrained(tmp)
        result.postprocessor.save_pretrained(tmp)

    adapter.write_dir_atomic(Path(directory), fill)
    return Path(directory)
