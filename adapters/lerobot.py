"""Inject the VLAAD risk token into LeRobot 0.6.1 policies (ACT, Diffusion), exactly.

How the risk reaches the patched policy: as a new **last element of ``observation.state``**
(already normalised by the policy's preprocessor, like every other state dimension). The policy's
``observation.state`` feature grows from ``(n,)`` to ``(n + 1,)``; every linear layer that reads the
state is replaced by a :class:`RiskLinear` that keeps the original ``weight``/``bias`` (same
state-dict keys) and adds a zero-initialised ``risk_weight`` for the new column, so at
initialisation the outputs are bitwise identical for any risk value:

* ACT: ``model.encoder_robot_state_input_proj`` and ``model.vae_encoder_robot_state_input_proj``.
* Diffusion: the FiLM ``cond_encoder`` linear of every U-Net residual block (the state is part of
  the global conditioning vector, once per observation step).

A zero token appended to a transformer's memory is *not* a no-op (softmax share of the projection
bias), which is why the risk widens the existing state input instead (NOTES.md).

Normalisation lives in LeRobot's processor pipelines, not in the policy:
:func:`inject_risk_processors` appends the risk's stats (std floored, see :func:`risk_stats`) to
every (un)normaliser step that knows ``observation.state`` and can insert a
:class:`RiskTokenProcessorStep` that fills the risk from a ``RiskToken`` stepped with the camera
frame. :func:`save_pretrained` / :func:`from_pretrained` round-trip the patched policy (and its
pipelines) with strict key checks: loading an *unpatched* checkpoint reports only ``risk_*`` as
missing, anything else is an error.
"""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

__all__ = [
    "DEFAULT_RISK_STATS",
    "add_risk_token_step",
    "MIN_RISK_STD",
    "RISK_MARKER_FILE",
    "RiskLinear",
    "RiskTokenProcessorStep",
    "SUPPORTED_POLICIES",
    "from_pretrained",
    "inject_risk",
    "inject_risk_processors",
    "load_processors",
    "load_state_dict_strict",
    "risk_info",
    "risk_parameters",
    "risk_stats",
    "save_pretrained",
]

OBS_STATE = "observation.state"  # == lerobot.utils.constants.OBS_STATE (kept literal: lazy import)
RISK_MARKER_FILE = "vlaad_risk.json"
MIN_RISK_STD = 0.05
# Known range of the token is [0, 1]: MEAN_STD then passes it through unchanged, MIN_MAX maps it to
# [-1, 1]. Any value works at init (zero weights); these keep the normalised risk O(1) for training.
DEFAULT_RISK_STATS: dict[str, float] = {
    "mean": 0.0,
    "std": 1.0,
    "min": 0.0,
    "max": 1.0,
    "q01": 0.0,
    "q99": 1.0,
    "q10": 0.0,
    "q50": 0.5,
    "q90": 1.0,
}
_PER_DIM_STAT = re.compile(r"^(mean|std|min|max|q\d+)$")
_ATTR = "_vlaad_risk"


# --------------------------------------------------------------------------------------------------
# The exact split linear


class RiskLinear(nn.Linear):
    """``y = base(x[..., kept]) + x[..., risk] @ risk_weight.T`` with ``risk_weight`` zero at init.

    Keeps the wrapped layer's ``weight`` and ``bias`` parameters (so checkpoints of the original
    policy load with only ``risk_weight`` missing) and is bitwise identical to it at init.

    Args:
        base: the original layer, reading ``total_in_features - len(risk_columns)`` inputs.
        risk_columns: indices of the risk inputs in the widened input vector.
        total_in_features: width of the widened input.
        activation: an elementwise activation the original applied *before* ``base`` (moved in
            here so it runs on exactly the original tensor layout: vectorised elementwise kernels
            may round differently at shifted positions, ~2e-7 seen for Mish).
    """

    def __init__(
        self,
        base: nn.Linear,
        risk_columns: Sequence[int],
        total_in_features: int,
        activation: nn.Module | None = None,
    ):
        nn.Module.__init__(self)
        risk = sorted(int(c) for c in risk_columns)
        if len(set(risk)) != len(risk) or not risk or risk[0] < 0 or risk[-1] >= total_in_features:
            raise ValueError(
                f"risk_columns must be distinct indices in [0, {total_in_features}); got {risk}"
            )
        if total_in_features - len(risk) != base.in_features:
            raise ValueError(
                f"expected base.in_features == total_in_features - len(risk_columns) = "
                f"{total_in_features - len(risk)}, got {base.in_features}"
            )
        kept = [i for i in range(total_in_features) if i not in set(risk)]
        self.in_features = base.in_features
        self.out_features = base.out_features
        self.total_in_features = total_in_features
        self.weight = base.weight  # (out, n_old)
        self.bias = base.bias  # (out,) or None
        self.risk_weight = nn.Parameter(
            torch.zeros(
                base.out_features, len(risk), dtype=base.weight.dtype, device=base.weight.device
            )
        )  # (out, n_risk)
        dev = base.weight.device
        self.register_buffer("risk_columns", torch.tensor(risk, device=dev), persistent=False)
        self.register_buffer("kept_columns", torch.tensor(kept, device=dev), persistent=False)
        self.risk_activation = activation  # parameter-free: adds no state-dict keys

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (..., total_in) -> (..., out)
        if x.shape[-1] != self.total_in_features:
            raise ValueError(
                f"expected input with last dim {self.total_in_features} (state + risk), got "
                f"{tuple(x.shape)}; did the preprocessor append the risk to observation.state?"
            )
        x_old = x.index_select(-1, self.kept_columns)  # (..., n_old), contiguous
        x_risk = x.index_select(-1, self.risk_columns)  # (..., n_risk)
        if self.risk_activation is not None:
            x_old, x_risk = self.risk_activation(x_old), self.risk_activation(x_risk)
        return F.linear(x_old, self.weight, self.bias) + F.linear(x_risk, self.risk_weight)

    def fold(self) -> nn.Linear:
        """One plain ``nn.Linear`` over the widened input (for export); equal up to rounding.

        The ``activation``, if any, is not included: apply it before the folded layer.
        """
        out = nn.Linear(self.total_in_features, self.out_features, bias=self.bias is not None)
        out = out.to(device=self.weight.device, dtype=self.weight.dtype)
        with torch.no_grad():
            out.weight[:, self.kept_columns] = self.weight
            out.weight[:, self.risk_columns] = self.risk_weight
            if self.bias is not None:
                out.bias.copy_(self.bias)
        return out

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, risk_columns={self.risk_columns.tolist()}, "
            f"out_features={self.out_features}, bias={self.bias is not None}"
        )


# --------------------------------------------------------------------------------------------------
# Policy patchers (one per LeRobot policy type)


def _replace(root: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, leaf = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, leaf, new)


def _patch_act(policy: nn.Module, n_state: int) -> list[str]:
    names = ["model.encoder_robot_state_input_proj"]
    if policy.config.use_vae:  # the VAE encoder reads the state during training only
        names.append("model.vae_encoder_robot_state_input_proj")
    for name in names:
        base = policy.get_submodule(name)
        _replace(policy, name, RiskLinear(base, [n_state], n_state + 1))
    return names


def _patch_diffusion(policy: nn.Module, n_state: int) -> list[str]:
    cfg = policy.config
    n_obs = cfg.n_obs_steps
    step_dim = cfg.diffusion_step_embed_dim
    names = []
    for name, module in list(policy.named_modules()):
        if type(module).__name__ != "DiffusionConditionalResidualBlock1d":
            continue
        lin_name = f"{name}.cond_encoder.1"
        base = policy.get_submodule(lin_name)
        act = module.cond_encoder[0]
        if not isinstance(act, nn.Mish) or not isinstance(base, nn.Linear):
            raise ValueError(f"unexpected cond_encoder layout in {name}: {module.cond_encoder}")
        per_step_old, rem = divmod(base.in_features - step_dim, n_obs)
        if rem or per_step_old < n_state:
            raise ValueError(
                f"unexpected Diffusion conditioning width {base.in_features} for "
                f"diffusion_step_embed_dim={step_dim}, n_obs_steps={n_obs}, state dim {n_state}"
            )
        # global_feature = [timestep_embed (E), per obs step s: state (n + 1), images, env]
        cols = [step_dim + s * (per_step_old + 1) + n_state for s in range(n_obs)]
        # Mish moves into the split (parameter-free, so the state-dict keys stay the same).
        module.cond_encoder[0] = nn.Identity()
        _replace(policy, lin_name, RiskLinear(base, cols, base.in_features + n_obs, activation=act))
        names.append(lin_name)
    if not names:
        raise ValueError("found no DiffusionConditionalResidualBlock1d in the Diffusion policy")
    return names


_PATCHERS: dict[str, Callable[[nn.Module, int], list[str]]] = {
    "act": _patch_act,
    "diffusion": _patch_diffusion,
}
SUPPORTED_POLICIES: tuple[str, ...] = tuple(_PATCHERS)


def _policy_type(policy: Any) -> str:
    name = getattr(policy, "name", None) or getattr(getattr(policy, "config", None), "type", None)
    if name not in _PATCHERS:
        raise ValueError(
            f"expected a LeRobot policy of type {list(SUPPORTED_POLICIES)}, got "
            f"{type(policy).__name__} (name={name!r})"
        )
    return name


def risk_info(policy: Any) -> dict[str, Any] | None:
    """The injection record of a patched policy (``None`` for an unpatched one)."""
    return getattr(policy, _ATTR, None)


def risk_parameters(policy: nn.Module) -> dict[str, nn.Parameter]:
    """The new parameters (leaf names ``risk_*``), by qualified name."""
    return {n: p for n, p in policy.named_parameters() if n.rpartition(".")[2].startswith("risk_")}


def inject_risk(policy: Any, *, copy_policy: bool = True) -> Any:
    """Return ``policy`` extended with the risk token as the last element of ``observation.state``.

    Args:
        policy: a LeRobot ``ACTPolicy`` or ``DiffusionPolicy`` (0.6.1) with an
            ``observation.state`` input feature.
        copy_policy: deep-copy first (default), so the caller's policy and config stay unchanged.

    Returns:
        The patched policy: ``config.input_features["observation.state"].shape == (n + 1,)``, new
        parameters ``*.risk_weight`` (zero), outputs identical to the original's in eval mode for
        every risk value. Pair it with :func:`inject_risk_processors`.
    """
    kind = _policy_type(policy)
    if risk_info(policy) is not None:
        raise ValueError("policy already carries a risk token (inject_risk was applied twice)")
    feats = policy.config.input_features
    if OBS_STATE not in feats:
        raise ValueError(
            f"expected an '{OBS_STATE}' input feature to carry the risk, got input features "
            f"{sorted(feats)}; add a state feature before pre-training the policy"
        )
    shape = tuple(feats[OBS_STATE].shape)
    if len(shape) != 1:
        raise ValueError(f"expected a 1-D '{OBS_STATE}' feature, got shape {shape}")
    if copy_policy:
        policy = copy.deepcopy(policy)
    n_state = shape[0]
    patched = _PATCHERS[kind](policy, n_state)
    from lerobot.configs import FeatureType, PolicyFeature

    policy.config.input_features[OBS_STATE] = PolicyFeature(
        type=FeatureType.STATE, shape=(n_state + 1,)
    )
    setattr(
        policy,
        _ATTR,
        {
            "format": 1,
            "policy_type": kind,
            "state_key": OBS_STATE,
            "state_dim": n_state,
            "risk_index": n_state,
            "patched_modules": patched,
        },
    )
    return policy


# --------------------------------------------------------------------------------------------------
# Normalisation stats and processor pipelines


def risk_stats(values: Any = None, *, min_std: float = MIN_RISK_STD) -> dict[str, float]:
    """Normalisation stats for the risk dimension.

    Args:
        values: observed risk values in [0, 1] (e.g. the fine-tuning dataset's); ``None`` gives
            :data:`DEFAULT_RISK_STATS`.
        min_std: floor for ``std`` and for ``max - min`` / quantile spreads (LeRobot divides by
            ``std + 1e-8``: a constant risk column would otherwise blow up).
    """
    if not min_std > 0:
        raise ValueError(f"min_std must be > 0, got {min_std}")
    if values is None:
        return dict(DEFAULT_RISK_STATS)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"expected a non-empty array of finite risk values, got {v.size} values")
    if v.min() < 0 or v.max() > 1:
        raise ValueError(
            f"expected risk values in [0, 1], got [{v.min():.3g}, {v.max():.3g}] — logits?"
        )
    out = {"mean": float(v.mean()), "std": max(float(v.std()), min_std)}
    lo, hi = float(v.min()), float(v.max())
    out["min"], out["max"] = lo, max(hi, lo + min_std)
    for lo_name, hi_name, a, b in (("q01", "q99", 1, 99), ("q10", "q90", 10, 90)):
        qa, qb = (float(x) for x in np.percentile(v, [a, b]))
        out[lo_name], out[hi_name] = qa, max(qb, qa + min_std)
    out["q50"] = float(np.percentile(v, 50))
    return out


def _append_stat(name: str, value: Any, n_state: int, rstats: dict[str, float]) -> Any:
    arr = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value)
    if not _PER_DIM_STAT.match(name) or arr.shape[-1:] != (n_state,):
        return value  # e.g. "count": not per dimension
    value = rstats.get(name)
    if value is None and name.startswith("q"):  # another quantile: interpolate in [min, max]
        value = rstats["min"] + int(name[1:]) / 100 * (rstats["max"] - rstats["min"])
    if value is None:
        raise ValueError(
            f"no risk value for state stat {name!r}; pass stats with keys {sorted(rstats)} + "
            f"{name!r}"
        )
    extra = np.full(arr.shape[:-1] + (1,), value, dtype=arr.dtype)
    return np.concatenate([arr, extra], axis=-1)


def _patch_norm_step(step: Any, n_state: int, rstats: dict[str, float]) -> bool:
    from lerobot.configs import PolicyFeature

    touched = False
    if OBS_STATE in step.features:
        ft = step.features[OBS_STATE]
        if tuple(ft.shape) == (n_state,):
            step.features = {**step.features, OBS_STATE: PolicyFeature(ft.type, (n_state + 1,))}
            touched = True
    if step.stats and OBS_STATE in step.stats:
        st = step.stats[OBS_STATE]
        widths = {
            np.shape(np.asarray(v.cpu() if isinstance(v, torch.Tensor) else v))[-1:]
            for k, v in st.items()
            if _PER_DIM_STAT.match(k)
        }
        if widths != {(n_state,)}:
            raise ValueError(
                f"expected '{OBS_STATE}' stats of width {n_state} in {type(step).__name__}, got "
                f"widths {sorted(w[0] if w else 0 for w in widths)}: wrong state_dim, or "
                "pipelines already patched?"
            )
        step.stats = {
            **step.stats,
            OBS_STATE: {k: _append_stat(k, v, n_state, rstats) for k, v in st.items()},
        }
        step.to()  # rebuild the tensor stats on the step's device
        touched = True
    return touched


def inject_risk_processors(
    preprocessor: Any,
    postprocessor: Any = None,
    *,
    state_dim: int,
    stats: dict[str, float] | None = None,
    token: Any = None,
    image_key: str = "observation.image",
) -> tuple[Any, Any]:
    """Copies of the policy's pipelines that know the risk dimension of ``observation.state``.

    Appends the risk's stats to every normaliser / unnormaliser step holding ``observation.state``
    stats or features, and, when ``token`` is given, inserts a :class:`RiskTokenProcessorStep`
    right before the first normaliser so the risk is filled from the camera frame.

    Args:
        preprocessor: the pretrained policy's ``PolicyProcessorPipeline`` (input side).
        postprocessor: its output pipeline, or ``None``.
        state_dim: ``n``, the state width *without* the risk.
        stats: from :func:`risk_stats`; ``None`` for :data:`DEFAULT_RISK_STATS`.
        token: a ``RiskToken`` (anything with ``step(frames)`` and ``reset()``), or ``None`` when the
            risk is already in the state (datasets written with risk).
        image_key: the camera observation the token watches.

    Returns:
        ``(preprocessor, postprocessor)`` — new objects; the arguments are unchanged.
    """
    from lerobot.processor.normalize_processor import _NormalizationMixin

    rstats = risk_stats(None) if stats is None else {**DEFAULT_RISK_STATS, **stats}
    if rstats["std"] < MIN_RISK_STD:
        raise ValueError(f"risk std must be >= {MIN_RISK_STD} (floored), got {rstats['std']}")
    pre = copy.deepcopy(preprocessor)
    post = copy.deepcopy(postprocessor) if postprocessor is not None else None
    found = False
    for pipe in (p for p in (pre, post) if p is not None):
        for step in pipe.steps:
            if isinstance(step, RiskTokenProcessorStep):
                raise ValueError("preprocessor already carries a RiskTokenProcessorStep")
            if isinstance(step, _NormalizationMixin):
                found |= _patch_norm_step(step, state_dim, rstats)
    if not found:
        raise ValueError(
            f"found no normaliser step with '{OBS_STATE}' of width {state_dim} in the pipelines; "
            "wrong state_dim, or pipelines already patched?"
        )
    if token is not None:
        pre = add_risk_token_step(pre, token, state_dim=state_dim, image_key=image_key)
    return pre, post


def add_risk_token_step(
    preprocessor: Any, token: Any, *, state_dim: int, image_key: str = "observation.image"
) -> Any:
    """Copy of a (risk-aware) preprocessor with a :class:`RiskTokenProcessorStep` inserted right
    before its first normaliser — e.g. for pipelines saved by a fine-tune on risk datasets."""
    from lerobot.processor.normalize_processor import _NormalizationMixin

    if any(isinstance(s, RiskTokenProcessorStep) for s in preprocessor.steps):
        raise ValueError("preprocessor already carries a RiskTokenProcessorStep")
    pre = copy.copy(preprocessor)  # shallow: steps are shared, the step list is new
    steps = list(pre.steps)
    at = next((i for i, s in enumerate(steps) if isinstance(s, _NormalizationMixin)), len(steps))
    steps.insert(at, RiskTokenProcessorStep(state_dim=state_dim, image_key=image_key, token=token))
    pre.steps = steps
    return pre


def _frames_uint8(image: Any) -> np.ndarray:
    """Camera frames of any LeRobot layout -> ``(N, H, W, 3)`` uint8."""
    x = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"expected a camera frame (H, W, 3) / (C, H, W) or a batch, got {x.shape}")
    if x.shape[-1] != 3 and x.shape[1] == 3:
        x = x.transpose(0, 2, 3, 1)  # (N, 3, H, W) -> (N, H, W, 3)
    if x.shape[-1] != 3:
        raise ValueError(f"expected 3 colour channels, got frame shape {x.shape[1:]}")
    if x.dtype == np.uint8:
        return np.ascontiguousarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        raise TypeError(f"expected uint8 or float frames, got {x.dtype}")
    if x.size and (x.min() < -1e-3 or x.max() > 1 + 1e-3):
        raise ValueError(
            f"float frames must be in [0, 1], got [{x.min():.3g}, {x.max():.3g}] — already "
            "normalised? put this step before the normaliser"
        )
    return (np.clip(x, 0.0, 1.0) * 255.0).round().astype(np.uint8)


def _register(cls: type) -> type:
    from lerobot.processor.pipeline import ProcessorStepRegistry

    name = "vlaad_risk_token"
    if name in ProcessorStepRegistry.list():  # module re-imported (e.g. importlib.reload)
        ProcessorStepRegistry.unregister(name)
    return ProcessorStepRegistry.register(name=name)(cls)


def _observation_step_base() -> type:
    from lerobot.processor.pipeline import ObservationProcessorStep

    return ObservationProcessorStep


@_register
@dataclass
class RiskTokenProcessorStep(_observation_step_base()):
    """LeRobot processor step: appends ``token.step(frame)`` to ``observation.state``.

    Place it before the normaliser (``inject_risk_processors(..., token=...)`` does). One token
    stream per batch row. A state that already has ``state_dim + 1`` entries (risk recorded in the
    dataset) passes through unchanged. Serialised without the token: reload with
    ``overrides={"vlaad_risk_token": {"token": token}}`` (:func:`load_processors` does).

    Attributes:
        state_dim: width of ``observation.state`` without the risk.
        image_key: camera observation fed to the token.
        state_key: the state observation.
        token: a ``RiskToken`` (``step(frames) -> probs``, ``reset()``); not serialised.
    """

    state_dim: int = 0
    image_key: str = "observation.image"
    state_key: str = OBS_STATE
    token: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.state_dim, int) or self.state_dim < 1:
            raise ValueError(f"state_dim must be an int >= 1, got {self.state_dim!r}")
        if self.token is not None and not (
            callable(getattr(self.token, "step", None))
            and callable(getattr(self.token, "reset", None))
        ):
            raise TypeError(
                f"token must have step(frames) and reset(), got {type(self.token).__name__}"
            )

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.state_key not in observation:
            raise ValueError(
                f"expected observation key {self.state_key!r}, got {sorted(observation)}"
            )
        state = torch.as_tensor(observation[self.state_key])
        if state.shape[-1] == self.state_dim + 1:
            return observation  # risk already present (recorded in the dataset)
        if state.shape[-1] != self.state_dim:
            raise ValueError(
                f"expected {self.state_key} with last dim {self.state_dim} (or "
                f"{self.state_dim + 1} with risk), got {tuple(state.shape)}"
            )
        if self.token is None:
            raise ValueError(
                "RiskTokenProcessorStep has no token: pass overrides={'vlaad_risk_token': "
                "{'token': token}} when loading the pipeline"
            )
        if self.image_key not in observation:
            raise ValueError(f"expected camera key {self.image_key!r}, got {sorted(observation)}")
        frames = _frames_uint8(observation[self.image_key])  # (N, H, W, 3)
        rows = 1 if state.ndim == 1 else int(np.prod(state.shape[:-1]))
        if frames.shape[0] != rows:
            raise ValueError(
                f"expected one frame per state row ({rows}), got {frames.shape[0]} frames"
            )
        probs = np.asarray(self.token.step(frames), dtype=np.float32).reshape(-1)  # (N,)
        if probs.shape != (rows,):
            raise ValueError(f"token returned {probs.shape} risks for {rows} frames")
        risk = torch.as_tensor(probs, device=state.device).to(
            state.dtype if state.is_floating_point() else torch.float32
        )
        risk = risk.reshape(*state.shape[:-1], 1)  # (..., 1)
        observation[self.state_key] = torch.cat([state.to(risk.dtype), risk], dim=-1)
        return observation

    def reset(self) -> None:
        if self.token is not None:
            self.token.reset()

    def get_config(self) -> dict[str, Any]:
        return {
            "state_dim": self.state_dim,
            "image_key": self.image_key,
            "state_key": self.state_key,
        }

    def transform_features(self, features: dict[Any, dict[str, Any]]) -> dict[Any, dict[str, Any]]:
        from lerobot.configs import PipelineFeatureType, PolicyFeature

        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        ft = obs.get(self.state_key)
        if ft is not None and tuple(ft.shape) == (self.state_dim,):
            obs = {**obs, self.state_key: PolicyFeature(ft.type, (self.state_dim + 1,))}
            features = {**features, PipelineFeatureType.OBSERVATION: obs}
        return features


# --------------------------------------------------------------------------------------------------
# Save / load


def load_state_dict_strict(policy: nn.Module, state_dict: dict[str, torch.Tensor]) -> list[str]:
    """Load weights; only ``risk_*`` parameters may be missing and nothing may be unexpected.

    Returns:
        The missing ``risk_*`` keys (left at their current, zero-initialised values).
    """
    result = policy.load_state_dict(state_dict, strict=False)
    missing = list(result.missing_keys)
    bad = [k for k in missing if not k.rpartition(".")[2].startswith("risk_")]
    if bad or result.unexpected_keys:
        raise ValueError(
            f"checkpoint does not match the policy: missing {bad}, unexpected "
            f"{list(result.unexpected_keys)} (only risk_* may be missing)"
        )
    return missing


def _load_safetensors_strict(policy: nn.Module, path: Path) -> list[str]:
    from safetensors.torch import load_file

    if not path.is_file():
        raise FileNotFoundError(f"expected weights at {path}")
    sd = load_file(str(path), device=str(next(policy.parameters()).device))
    # LeRobot saves with safetensors' save_model, which drops aliases of shared tensors: accept a
    # missing key when another key of the same storage was loaded.
    own = policy.state_dict()
    by_ptr: dict[int, list[str]] = {}
    for k, v in own.items():
        by_ptr.setdefault(v.data_ptr(), []).append(k)
    for names in by_ptr.values():
        present = [n for n in names if n in sd]
        for n in names:
            if n not in sd and present:
                sd[n] = sd[present[0]]
    return load_state_dict_strict(policy, sd)


def _policy_class(kind: str) -> type:
    if kind == "act":
        from lerobot.policies.act.modeling_act import ACTPolicy

        return ACTPolicy
    if kind == "diffusion":
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        return DiffusionPolicy
    raise ValueError(f"expected policy type in {list(SUPPORTED_POLICIES)}, got {kind!r}")


def _write_dir_atomic(directory: Path, fill: Callable[[Path], None]) -> None:
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        fill(tmp)
        if directory.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old.", dir=directory.parent))
            os.replace(directory, old / "d")
            os.replace(tmp, directory)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, directory)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def save_pretrained(
    policy: Any, directory: str | Path, *, preprocessor: Any = None, postprocessor: Any = None
) -> Path:
    """Save a patched policy (LeRobot layout + ``vlaad_risk.json``), atomically.

    Writes ``config.json`` + ``model.safetensors`` (LeRobot's own ``save_pretrained``), the
    pipelines if given (``policy_preprocessor.json`` / ``policy_postprocessor.json`` + stats
    safetensors) and the injection record.
    """
    info = risk_info(policy)
    if info is None:
        raise ValueError("expected a policy patched by inject_risk, got an unpatched one")

    def fill(tmp: Path) -> None:
        policy.save_pretrained(tmp)
        if preprocessor is not None:
            preprocessor.save_pretrained(tmp)
        if postprocessor is not None:
            postprocessor.save_pretrained(tmp)
        (tmp / RISK_MARKER_FILE).write_text(json.dumps(info, indent=2, sort_keys=True))

    _write_dir_atomic(Path(directory), fill)
    return Path(directory)


def from_pretrained(directory: str | Path, *, device: str | None = None) -> Any:
    """Load a patched policy, strictly.

    * A directory written by :func:`save_pretrained` loads with no missing or unexpected keys.
    * A plain LeRobot ACT / Diffusion checkpoint is loaded and patched: only ``risk_*`` are missing
      (zero-initialised), so the result behaves exactly like the checkpoint.

    The policy is returned in eval mode (LeRobot's convention).
    """
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.configs.policies import PreTrainedConfig

    directory = Path(directory)
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(
            f"expected a LeRobot policy directory with config.json: {directory}"
        )
    cfg = PreTrainedConfig.from_pretrained(str(directory))
    if device is not None:
        cfg.device = device
    marker = directory / RISK_MARKER_FILE
    info = json.loads(marker.read_text()) if marker.is_file() else None
    if info is not None:
        if info.get("format") != 1 or info.get("policy_type") != cfg.type:
            raise ValueError(f"unsupported {RISK_MARKER_FILE}: {info} for policy type {cfg.type}")
        n = int(info["state_dim"])
        if tuple(cfg.input_features[OBS_STATE].shape) != (n + 1,):
            raise ValueError(
                f"config.json state shape {cfg.input_features[OBS_STATE].shape} does not match "
                f"{RISK_MARKER_FILE} state_dim {n} + risk"
            )
        cfg.input_features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(n,))
    policy = _policy_class(cfg.type)(cfg)
    policy = inject_risk(policy, copy_policy=False)
    missing = _load_safetensors_strict(policy, directory / "model.safetensors")
    if info is not None and missing:
        raise ValueError(f"patched checkpoint {directory} lacks {missing}")
    policy.to(cfg.device)
    policy.eval()
    return policy


def load_processors(directory: str | Path, *, token: Any = None) -> tuple[Any, Any]:
    """Load the pipelines saved beside a patched policy; ``token`` fills the risk step."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import (
        batch_to_transition,
        policy_action_to_transition,
        transition_to_batch,
        transition_to_policy_action,
    )

    directory = Path(directory)
    saved = json.loads((directory / "policy_preprocessor.json").read_text())
    has_step = any(s.get("registry_name") == "vlaad_risk_token" for s in saved.get("steps", []))
    overrides = {"vlaad_risk_token": {"token": token}} if has_step and token is not None else {}
    if token is not None and not has_step:
        raise ValueError(
            f"{directory} has no RiskTokenProcessorStep; build one with inject_risk_processors"
        )
    pre = PolicyProcessorPipeline.from_pretrained(
        str(directory),
        config_filename="policy_preprocessor.json",
        overrides=overrides,
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    post = PolicyProcessorPipeline.from_pretrained(
        str(directory),
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post
