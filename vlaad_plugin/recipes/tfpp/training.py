"""Behaviour cloning of the TF++-style policy: pre-training and the 5-epoch fine-tune.

The recipe (paper, appendix "Downstream Integration"): pre-train by behaviour cloning on the
privileged expert's demonstrations -> the *pretrained checkpoint*; then fine-tune it for **5
epochs at lr 1e-4** with all other hyperparameters unchanged, either with the risk token (policy
patched by :func:`vlaad_plugin.adapters.tfpp.inject_risk`, risk computed causally by a
``RiskToken`` over each episode's frames) or without it (the "fine-tuned w/o VLAAD" control).

Unlike TF++'s train script (whose ``--continue_epoch`` default makes a resumed 5-epoch run do
nothing), :func:`train_bc` counts the optimiser steps it actually took and raises if they differ
from ``epochs * batches_per_epoch``.

The fine-tuned rows differ only by the token: :func:`train_bc` reseeds torch (dropout masks) and
its own shuffling generator from ``BCConfig.seed`` at the start of every run, `inject_risk` draws
the risk layers from a generator of their own, and :func:`finetune` turns the decoder's
*cross-attention* dropout off for every row (`same_dropout_masks`): its mask spans the memory,
which has one more token in the token rows, so it would give each row other masks (and shift every
later draw); every other dropout keeps its rate and sees the same masks in every row.
``tests/test_row_equivalence.py`` checks that a token carrying no information trains exactly as
the control.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from vlaad_plugin.adapters.tfpp import (
    inject_risk,
    is_risk_injected,
    risk_delta,
    risk_parameters,
)
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset, compute_risk, history_rows
from vlaad_plugin.strict import StrictConfig, check_bool, check_float, check_int
from vlaad_plugin.windows import history_index

__all__ = [
    "BCConfig",
    "TrainResult",
    "train_bc",
    "pretrain",
    "finetune",
    "risk_movement",
    "same_dropout_masks",
    "risk_sample_weight",
]


@dataclass(frozen=True)
class BCConfig(StrictConfig):
    """Behaviour-cloning hyperparameters, shared by pre-training and fine-tuning.

    Attributes:
        lr: AdamW learning rate for pre-training (fine-tuning overrides it with 1e-4).
        batch_size: samples per optimiser step.
        weight_decay: AdamW weight decay.
        amsgrad: AdamW's amsgrad flag (TF++ uses it).
        grad_clip: max gradient norm (0 disables clipping).
        seed: seeds the shuffling and torch (dropout masks) at the start of every run.
        risk_lr_scale: the ``risk_*`` parameters learn at ``lr * risk_lr_scale`` (1.0: the paper,
            one learning rate for all; a lever of issue 15 for the zero-initialised risk weights,
            which otherwise move by ~1e-2 in 5 epochs).
    """

    lr: float = 3e-4
    batch_size: int = 32
    weight_decay: float = 0.01
    amsgrad: bool = True
    grad_clip: float = 1.0
    seed: int = 0
    risk_lr_scale: float = 1.0

    def __post_init__(self) -> None:
        check_float(self, "lr", minimum=0.0, inclusive=False)
        check_int(self, "batch_size", minimum=1)
        check_float(self, "weight_decay", minimum=0.0)
        check_bool(self, "amsgrad")
        check_float(self, "grad_clip", minimum=0.0)
        check_int(self, "seed")
        check_float(self, "risk_lr_scale", minimum=0.0, inclusive=False)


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


def _checked_risk(policy, data: DrivingDataset, epochs: int, risk) -> np.ndarray | None:
    """Validate `train_bc`'s inputs; returns ``risk`` as (N,) float32 (None: no risk input)."""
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
        history = policy.risk_history_length
        risk = np.asarray(risk, dtype=np.float32)
        risk = risk.reshape(-1) if history == 1 else risk
        want = (n,) if history == 1 else (n, history)
        if risk.shape != want:
            raise ValueError(
                f"risk must be {want} (the policy reads {history} risk value(s) per row; "
                f"finetune builds the history from (N,)), got {risk.shape}"
            )
    if pc.use_target_point and "target_point" not in data:
        raise ValueError(
            "policy.config.use_target_point is True but the dataset has no target_point"
        )
    return risk


def _checked_weights(sample_weight, n: int, parallel) -> np.ndarray | None:
    """Validate `train_bc`'s ``sample_weight``: None, or (n,) finite, >= 0, not all zero."""
    if sample_weight is None:
        return None
    if parallel is not None:
        raise ValueError("sample_weight is implemented for one process (parallel=None)")
    w = np.asarray(sample_weight, dtype=np.float32)
    if w.shape != (n,):
        raise ValueError(f"sample_weight must be ({n},) (one weight per row), got {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any() or not w.any():
        raise ValueError("sample_weight must be finite and >= 0, and not all zero")
    return w


def risk_sample_weight(risk: np.ndarray, strength: float) -> np.ndarray:
    """Each row's loss weight from its risk: ``1 + strength * r``, normalised to mean 1.

    ``risk`` is (N,) in [0, 1], or (N, H) histories, whose current (last) value counts. With
    ``strength`` 9 a row at risk 1 weighs 10 x one at risk 0; the mean of 1 keeps the loss's
    scale, so the learning rate means what it meant (a lever of issue 15: the near-collision
    states the token is about get more of the gradient).
    """
    if (
        isinstance(strength, bool)
        or not isinstance(strength, int | float)
        or not math.isfinite(strength)
        or strength < 0
    ):
        raise ValueError(f"risk weight strength: expected a number >= 0, got {strength!r}")
    r = np.asarray(risk, dtype=np.float64)
    r = r[:, -1] if r.ndim == 2 else r  # (N,)
    if r.ndim != 1 or not np.isfinite(r).all() or (r < 0).any() or (r > 1).any():
        raise ValueError(f"risk must be (N,) or (N, H) in [0, 1], got shape {np.shape(risk)}")
    w = 1.0 + float(strength) * r  # (N,)
    return (w / w.mean()).astype(np.float32)


def _param_groups(policy, config: BCConfig):
    """All parameters at ``config.lr``; with ``risk_lr_scale != 1`` the ``risk_*`` ones in a
    group of their own at ``lr * risk_lr_scale`` (scale 1: the one group of the paper's recipe)."""
    risk = {id(p) for p in risk_parameters(policy).values()} if is_risk_injected(policy) else set()
    if config.risk_lr_scale == 1.0 or not risk:
        return policy.parameters()
    return [
        {"params": [p for p in policy.parameters() if id(p) not in risk]},
        {
            "params": [p for p in policy.parameters() if id(p) in risk],
            "lr": config.lr * config.risk_lr_scale,
        },
    ]


def train_bc(
    policy,
    data: DrivingDataset,
    *,
    epochs: int,
    config: BCConfig | None = None,
    lr: float | None = None,
    risk: np.ndarray | None = None,
    log: Callable[[str], None] | None = print,
    parallel=None,
    on_step: Callable[[float], None] | None = None,
    sample_weight: np.ndarray | None = None,
) -> TrainResult:
    """Behaviour cloning (L1 waypoints + weighted CE speed classes) with AdamW, in place.

    Args:
        policy: a ``TFPPStylePolicy`` (risk-injected iff ``risk`` is given).
        data: the samples; waypoint count must match ``policy.config.num_waypoints``.
        epochs: full passes over ``data`` (>= 1); every one is run, and counted.
        config: hyperparameters (default ``BCConfig()``); ``lr`` overrides ``config.lr``.
        risk: (N,) risk per row for a risk-injected policy; (N, H) for one injected with
            ``risk_history=H`` (`dataset.history_rows`).
        log: called with one line per epoch (None: silent).
        parallel: optional data-parallel hooks (None: one process, unchanged behaviour), e.g.
            ``vlaad_plugin.distributed.ddp_policy.RowShardedDDP``: ``setup(policy)`` returns the
            module to run forward (a DDP wrapper), ``rows(idx)`` this process's rows of the
            global batch ``idx``, ``loss(policy, out, waypoints, speed_class, idx, rows)`` the
            loss to back-propagate and the global batch's parts, ``teardown(policy)``.
        on_step: called with each optimiser step's loss (None: nothing).
        sample_weight: (N,) weight of each row's loss (None: all equal, the paper;
            `risk_sample_weight` for a lever of issue 15); one process only.

    Returns:
        A :class:`TrainResult` with per-epoch mean loss / l1 / ce / seconds / steps.
    """
    config = config or BCConfig()
    if lr is not None:
        config = dataclasses.replace(config, lr=lr)
    risk = _checked_risk(policy, data, epochs, risk)
    injected = risk is not None
    weights = _checked_weights(sample_weight, len(data), parallel)
    n = len(data)
    pc = policy.config

    device = next(policy.parameters()).device
    optimizer = torch.optim.AdamW(
        _param_groups(policy, config),
        lr=config.lr,
        weight_decay=config.weight_decay,
        amsgrad=config.amsgrad,
    )
    batches_per_epoch = math.ceil(n / config.batch_size)
    result = TrainResult(expected_steps=epochs * batches_per_epoch, config=config.to_dict())
    gen = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)  # every run starts from the same dropout stream
    cls_targets = policy.speed_to_class(torch.from_numpy(data["target_speed"])).cpu()
    frames = data["frames"]  # (N, S, S, 3)
    # A frame-history policy reads each row's last F frames of its episode, oldest first.
    frame_rows = (
        history_index(data.episodes(), pc.frame_history)  # (N, F)
        if pc.frame_history > 1
        else np.arange(n)  # (N,)
    )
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
            image = torch.from_numpy(frames[frame_rows[rows]]).to(device)  # (b, [F,] S, S, 3)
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
                w = None if weights is None else torch.from_numpy(weights[rows])  # (b,)
                loss, parts = policy.loss(out, waypoints, cls_targets[rows], w)
            else:
                loss, parts = parallel.loss(policy, out, waypoints, cls_targets, idx, rows)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip)
            optimizer.step()
            steps += 1
            if on_step is not None:
                on_step(float(parts["loss"]))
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
    config: BCConfig | None = None,
    seed: int = 0,
    log: Callable[[str], None] | None = print,
    parallel=None,
    risk: np.ndarray | None = None,
    same_masks: bool = False,
):
    """Train a fresh ``TFPPStylePolicy`` by behaviour cloning -> the pretrained checkpoint.

    The hyperparameters are recorded in ``policy.metadata["train_config"]`` (saved by
    ``save_pretrained``) so :func:`finetune` reuses them with only the learning rate changed.

    ``risk`` (N,): the policy is risk-injected (`inject_risk`, the paper's settings: exact at
    init) before its first step and learns with the risk from the start (a lever of issue 15;
    None: the paper, no risk). ``same_masks``: the decoder's cross-attention dropout off
    (`same_dropout_masks`), so that checkpoints pretrained with and without a risk draw the same
    dropout masks, as the fine-tuned rows do.

    Returns:
        ``(policy, TrainResult)``.
    """
    if policy_config is None:
        frame = int(data["frames"].shape[1])
        policy_config = TFPPConfig.default(
            image_size=frame, num_waypoints=int(data["waypoints"].shape[1])
        )
    config = config or BCConfig(seed=seed)
    policy = TFPPStylePolicy(policy_config, seed=seed)
    if risk is not None:
        policy = inject_risk(policy, inplace=True)
    if same_masks:
        same_dropout_masks(policy)
    result = train_bc(
        policy, data, epochs=epochs, config=config, log=log, parallel=parallel, risk=risk
    )
    record = {"epochs": epochs, "steps": result.steps, "rows": len(data), "seed": seed}
    if risk is not None or same_masks:  # a lever of issue 15
        record.update(with_risk=risk is not None, cross_attention_dropout=0.0)
    policy.metadata = {"train_config": config.to_dict(), "pretrain": record}
    return policy, result


def same_dropout_masks(policy: torch.nn.Module) -> torch.nn.Module:
    """Turn off the cross-attention dropout of every ``nn.TransformerDecoderLayer`` (in place).

    Its mask spans the decoder's memory, which the token rows extend by one token: with it on,
    each row would draw other masks and shift every later draw of the dropout stream. The other
    dropouts (self-attention, residual, feed-forward) have the same shapes in every row and keep
    their rate.
    """
    for module in policy.modules():
        if isinstance(module, torch.nn.TransformerDecoderLayer):
            module.multihead_attn.dropout = 0.0
    return policy


def finetune(
    policy,
    data: DrivingDataset,
    epochs: int = 5,
    lr: float = 1e-4,
    token=None,
    *,
    risk: np.ndarray | None = None,
    config: BCConfig | None = None,
    copy_policy: bool = True,
    log: Callable[[str], None] | None = print,
    parallel=None,
    on_step: Callable[[float], None] | None = None,
    risk_lr_scale: float | None = None,
    risk_input: str = "probability",
    risk_history: int = 1,
    seed_offset: int = 0,
    risk_weight: float = 0.0,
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
            ``policy.metadata["train_config"]``, else ``BCConfig()``.
        copy_policy: train a deep copy (default) so the pretrained policy stays untouched.
        log: per-epoch log line sink.
        parallel: data-parallel hooks passed to :func:`train_bc` (None: one process).
        on_step: called with each optimiser step's loss.
        risk_lr_scale: overrides ``config.risk_lr_scale`` (None: keep it; 1.0 is the paper).
        risk_input: ``inject_risk``'s ``risk_input`` when this call patches the policy
            (``"probability"``: the paper; ``"logit"``: a lever).
        risk_history: ``inject_risk``'s ``risk_history`` when this call patches the policy (1:
            the paper; ``H``: a lever): each row then reads its episode's last H risks
            (`dataset.history_rows`, from the (N,) risk).
        seed_offset: added to ``config.seed`` (0: the recorded seed, which every row of a
            comparison shares; ``k``: another shuffling order and dropout stream, a lever).
        risk_weight: each row's loss weighted ``1 + risk_weight * r`` by its own risk, mean 1
            (`risk_sample_weight`; 0: unweighted, the paper; a lever, risk rows only).

    Every row trains from the same seeded state with the same dropout masks
    (`same_dropout_masks`; see the module docstring).

    Returns:
        ``(policy, TrainResult)``; ``result.steps == epochs * ceil(N / batch_size)`` is checked.
    """
    if token is not None and risk is not None:
        raise ValueError("pass either token= or risk=, not both")
    config = _finetune_config(policy, config, risk_lr_scale, seed_offset)
    if copy_policy:
        policy = copy.deepcopy(policy)
    with_risk = token is not None or risk is not None
    if with_risk and not is_risk_injected(policy):
        policy = inject_risk(policy, inplace=True, risk_input=risk_input, risk_history=risk_history)
    if not with_risk and is_risk_injected(policy):
        raise ValueError(
            "the policy is risk-injected but no token/risk was given; the w/o-VLAAD control "
            "fine-tunes the unpatched pretrained policy"
        )
    if risk_weight and not with_risk:
        raise ValueError("risk_weight weights rows by their risk: give token= or risk=")
    risk, weights = _rows_risk(policy, data, token, risk, risk_weight, log)
    history = policy.risk_history_length if with_risk else 1
    same_dropout_masks(policy)
    result = train_bc(
        policy,
        data,
        epochs=epochs,
        config=config,
        lr=lr,
        risk=risk,
        log=log,
        parallel=parallel,
        on_step=on_step,
        sample_weight=weights,
    )
    record = {
        "epochs": epochs,
        "lr": lr,
        "steps": result.steps,
        "rows": len(data),
        "with_risk": with_risk,
        "cross_attention_dropout": 0.0,
    }
    if config.risk_lr_scale != 1.0:  # a lever of issue 15 (the paper: one learning rate)
        record["risk_lr_scale"] = config.risk_lr_scale
    if history > 1:  # a lever of issue 15 (the paper: the current risk only)
        record["risk_history"] = history
    if risk_weight:  # a lever of issue 15 (the paper: every row weighs the same)
        record["risk_weight"] = risk_weight
    policy.metadata = {**getattr(policy, "metadata", {}), "finetune": record}
    return policy, result


def _rows_risk(policy, data: DrivingDataset, token, risk, risk_weight: float, log):
    """A fine-tune's risk input and loss weights: ``risk`` (or the token's, computed causally
    over ``data``) as the policy reads it, (N,) or (N, H) histories, and the rows' weights
    (`risk_sample_weight`; None: unweighted). No risk: ``(None, None)``."""
    if token is not None:
        t0 = time.perf_counter()
        risk = compute_risk(data, token)
        if log is not None:
            log(f"risk computed causally for {len(data)} rows in {time.perf_counter() - t0:.2f}s")
    if risk is None:
        return None, None
    weights = risk_sample_weight(risk, risk_weight) if risk_weight else None
    history = policy.risk_history_length
    if history > 1 and np.ndim(risk) == 1:
        risk = history_rows(data, risk, history)  # (N,) -> (N, H), causal within each episode
    return risk, weights


def _finetune_config(
    policy, config: BCConfig | None, risk_lr_scale: float | None, seed_offset: int
) -> BCConfig:
    """The hyperparameters a fine-tune runs with: ``config``, else the ones the checkpoint
    recorded, else ``BCConfig()``; then a lever's risk lr scale and seed offset (`finetune`)."""
    if config is None:
        recorded = getattr(policy, "metadata", {}).get("train_config")
        config = BCConfig.from_dict(recorded) if recorded else BCConfig()
    if risk_lr_scale is not None:
        config = config.replace(risk_lr_scale=risk_lr_scale)
    if isinstance(seed_offset, bool) or not isinstance(seed_offset, int) or seed_offset < 0:
        raise ValueError(f"seed_offset: expected an int >= 0, got {seed_offset!r}")
    return config.replace(seed=config.seed + seed_offset)


def risk_movement(policy) -> dict[str, float]:
    """How far training moved a risk-injected policy's ``risk_*`` parameters from their initial
    values (`inject_risk` with the policy's recorded settings: its own seeded first layer, a
    zero last layer), and what the token then does.

    Returns:
        ``max_abs``: the largest change of any risk parameter; ``out_norm``: the L2 norm of the
        zero-initialised last layer (weight and bias); ``spread``: ``||Δ(1) - Δ(0)||``, how far
        apart the token puts risk 0 and risk 1 (in the state token's units).
    """
    if not is_risk_injected(policy):
        raise ValueError("risk_movement: the policy has no risk input")
    with torch.random.fork_rng(devices=[]):  # a throw-away policy: the global RNG is untouched
        fresh = inject_risk(TFPPStylePolicy(policy.config), **policy.risk_injection_settings)
    start, now = risk_parameters(fresh), risk_parameters(policy)
    with torch.no_grad():
        max_abs = max(float((now[k].cpu() - start[k]).abs().max()) for k in now)
        last = [v for k, v in now.items() if k.startswith("risk_encoder.2.")]
        out_norm = float(torch.sqrt(sum((v.double() ** 2).sum() for v in last)))
        history = policy.risk_history_length
        ends = risk_delta(policy, torch.tensor([[0.0], [1.0]]).expand(2, history))  # (2, D)
        spread = float((ends[1] - ends[0]).norm())
    return {"max_abs": max_abs, "out_norm": out_norm, "spread": spread}
