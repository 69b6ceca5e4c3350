"""LeRobot processor pipelines that know the risk: its normalisation stats and the token step.

Normalisation lives in LeRobot's processor pipelines, not in the policy: :func:`inject_risk_processors`
adds the risk's stats (std floored, see :func:`risk_stats`) to every (un)normaliser step that knows
``observation.state`` — appended to the state's stats, or as the stats of its own
``observation.risk`` feature — and can insert a :class:`RiskTokenProcessorStep` that fills the risk
from a ``RiskToken`` stepped with the camera frame.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor.normalize_processor import _NormalizationMixin
from lerobot.processor.pipeline import ObservationProcessorStep, ProcessorStepRegistry

from vlaad_plugin.adapters.lerobot.surgery import OBS_STATE, RISK_FEATURES

__all__ = [
    "DEFAULT_RISK_STATS",
    "MIN_RISK_STD",
    "RiskTokenProcessorStep",
    "add_risk_token_step",
    "inject_risk_processors",
    "risk_stats",
]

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
# _NormalizationMixin is LeRobot's (private) base of NormalizerProcessorStep and
# UnnormalizerProcessorStep: the one type that holds "features" and "stats".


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


def _risk_column(name: str, value: Any, n_state: int, rstats: dict[str, float]) -> Any:
    """The risk's entry for one state stat: an array ``(..., 1)``, or None (not per dimension)."""
    arr = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value)
    if not _PER_DIM_STAT.match(name) or arr.shape[-1:] != (n_state,):
        return None  # e.g. "count": not per dimension
    value = rstats.get(name)
    if value is None and name.startswith("q"):  # another quantile: interpolate in [min, max]
        value = rstats["min"] + int(name[1:]) / 100 * (rstats["max"] - rstats["min"])
    if value is None:
        raise ValueError(
            f"no risk value for state stat {name!r}; pass stats with keys {sorted(rstats)} + "
            f"{name!r}"
        )
    return arr, np.full(arr.shape[:-1] + (1,), value, dtype=arr.dtype)


def _append_stat(name: str, value: Any, n_state: int, rstats: dict[str, float]) -> Any:
    col = _risk_column(name, value, n_state, rstats)
    return value if col is None else np.concatenate(col, axis=-1)


def _feature_stats(state_stats: dict[str, Any], n_state: int, rstats: dict[str, float]) -> dict:
    """Stats of the ``observation.risk`` feature, with the state's stat names (per-dim ones)."""
    out = {}
    for k, v in state_stats.items():
        col = _risk_column(k, v, n_state, rstats)
        if col is not None:
            out[k] = col[1]
    return out


def _patch_norm_step(step: Any, n_state: int, rstats: dict[str, float], feature: str) -> bool:
    touched = False
    if OBS_STATE in step.features:
        ft = step.features[OBS_STATE]
        if tuple(ft.shape) == (n_state,) and feature == OBS_STATE:
            step.features = {**step.features, OBS_STATE: PolicyFeature(ft.type, (n_state + 1,))}
            touched = True
        elif tuple(ft.shape) == (n_state,) and feature not in step.features:
            step.features = {**step.features, feature: PolicyFeature(ft.type, (1,))}
            touched = True
    if step.stats and feature != OBS_STATE and feature in step.stats:
        raise ValueError(f"{type(step).__name__} already has stats for {feature!r}")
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
        if feature == OBS_STATE:
            new = {OBS_STATE: {k: _append_stat(k, v, n_state, rstats) for k, v in st.items()}}
        else:
            new = {feature: _feature_stats(st, n_state, rstats)}
        step.stats = {**step.stats, **new}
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
    feature: str = OBS_STATE,
) -> tuple[Any, Any]:
    """Copies of the policy's pipelines that know the risk (as ``inject_risk(feature=...)`` does).

    Adds the risk's stats to every normaliser / unnormaliser step holding ``observation.state``
    stats or features (appended to the state's, or as the ``observation.risk`` feature's own), and,
    when ``token`` is given, inserts a :class:`RiskTokenProcessorStep` right before the first
    normaliser so the risk is filled from the camera frame.

    Args:
        preprocessor: the pretrained policy's ``PolicyProcessorPipeline`` (input side).
        postprocessor: its output pipeline, or ``None``.
        state_dim: ``n``, the state width *without* the risk.
        stats: from :func:`risk_stats`; ``None`` for :data:`DEFAULT_RISK_STATS`.
        token: a ``RiskToken`` (anything with ``step(frames)`` and ``reset()``), or ``None`` when the
            risk is already in the state (datasets written with risk).
        image_key: the camera observation the token watches.
        feature: ``"observation.state"`` (default) or ``"observation.risk"``, as for the policy.

    Returns:
        ``(preprocessor, postprocessor)`` — new objects; the arguments are unchanged.
    """
    if feature not in RISK_FEATURES:
        raise ValueError(f"feature: expected one of {RISK_FEATURES}, got {feature!r}")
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
                found |= _patch_norm_step(step, state_dim, rstats, feature)
    if not found:
        raise ValueError(
            f"found no normaliser step with '{OBS_STATE}' of width {state_dim} in the pipelines; "
            "wrong state_dim, or pipelines already patched?"
        )
    if token is not None:
        pre = add_risk_token_step(
            pre, token, state_dim=state_dim, image_key=image_key, feature=feature
        )
    return pre, post


def add_risk_token_step(
    preprocessor: Any,
    token: Any,
    *,
    state_dim: int,
    image_key: str = "observation.image",
    feature: str = OBS_STATE,
) -> Any:
    """Copy of a (risk-aware) preprocessor with a :class:`RiskTokenProcessorStep` inserted right
    before its first normaliser — e.g. for pipelines saved by a fine-tune on risk datasets."""
    if any(isinstance(s, RiskTokenProcessorStep) for s in preprocessor.steps):
        raise ValueError("preprocessor already carries a RiskTokenProcessorStep")
    pre = copy.copy(preprocessor)  # shallow: steps are shared, the step list is new
    steps = list(pre.steps)
    at = next((i for i, s in enumerate(steps) if isinstance(s, _NormalizationMixin)), len(steps))
    step = RiskTokenProcessorStep(
        state_dim=state_dim, image_key=image_key, feature=feature, token=token
    )
    steps.insert(at, step)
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
    name = "vlaad_risk_token"
    if name in ProcessorStepRegistry.list():  # module re-imported (e.g. importlib.reload)
        ProcessorStepRegistry.unregister(name)
    return ProcessorStepRegistry.register(name=name)(cls)


@_register
@dataclass
class RiskTokenProcessorStep(ObservationProcessorStep):
    """LeRobot processor step: puts ``token.step(frame)`` into the observation.

    By default the risk is appended to ``observation.state``; with ``feature="observation.risk"``
    it is written to that key, shape ``(..., 1)``. Place the step before the normaliser
    (``inject_risk_processors(..., token=...)`` does). One token stream per batch row. A risk
    already present (recorded in the dataset: a state of ``state_dim + 1`` entries, or the
    feature's key) passes through unchanged. Serialised without the token: reload with
    ``overrides={"vlaad_risk_token": {"token": token}}`` (``load_processors`` does).

    Attributes:
        state_dim: width of ``observation.state`` without the risk.
        image_key: camera observation fed to the token.
        state_key: the state observation.
        feature: where the risk goes: ``state_key`` (default) or ``"observation.risk"``.
        token: a ``RiskToken`` (``step(frames) -> probs``, ``reset()``); not serialised.
    """

    state_dim: int = 0
    image_key: str = "observation.image"
    state_key: str = OBS_STATE
    feature: str = OBS_STATE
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
        own_key = self.feature != self.state_key
        if (own_key and self.feature in observation) or (
            not own_key and state.shape[-1] == self.state_dim + 1
        ):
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
        if own_key:
            observation[self.feature] = risk
        else:
            observation[self.state_key] = torch.cat([state.to(risk.dtype), risk], dim=-1)
        return observation

    def reset(self) -> None:
        if self.token is not None:
            self.token.reset()

    def get_config(self) -> dict[str, Any]:
        config = {
            "state_dim": self.state_dim,
            "image_key": self.image_key,
            "state_key": self.state_key,
        }
        if self.feature != self.state_key:  # saved pipelines of the default stay as they were
            config["feature"] = self.feature
        return config

    def transform_features(self, features: dict[Any, dict[str, Any]]) -> dict[Any, dict[str, Any]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        ft = obs.get(self.state_key)
        if ft is not None and tuple(ft.shape) == (self.state_dim,):
            if self.feature == self.state_key:
                obs = {**obs, self.state_key: PolicyFeature(ft.type, (self.state_dim + 1,))}
            else:
                obs = {**obs, self.feature: PolicyFeature(FeatureType.STATE, (1,))}
            features = {**features, PipelineFeatureType.OBSERVATION: obs}
        return features
