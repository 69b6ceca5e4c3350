"""Policy surgery for LeRobot 0.6.1 ACT / Diffusion: widen every layer that reads the state.

Every linear layer that reads ``observation.state`` becomes a
:class:`~vlaad_plugin.adapters.layers.GatheredRiskLinear` over ``[state (n), risk (1)]``: the
original ``weight`` / ``bias`` (same state-dict keys) plus a zero-initialised ``risk_weight``, so
at initialisation the outputs are bitwise identical for any risk value:

* ACT: ``model.encoder_robot_state_input_proj`` and ``model.vae_encoder_robot_state_input_proj``.
* Diffusion: the FiLM ``cond_encoder`` linear of every U-Net residual block (the state is part of
  the global conditioning vector, once per observation step).

A zero token appended to a transformer's memory is *not* a no-op (softmax share of the projection
bias), which is why the risk widens the existing state input instead (NOTES.md) — also when it
arrives as its own feature.

Where the risk arrives (``inject_risk(policy, feature=...)``):

* ``"observation.state"`` (default): as a new last element of the state; the state feature grows
  from ``(n,)`` to ``(n + 1,)``.
* ``"observation.risk"``: as its own feature of shape ``(1,)``, beside an unchanged ``(n,)`` state
  (LeRobot's pattern for an extra input such as ``observation.environment_state``; a dataset key
  ``observation.risk`` becomes a STATE feature in ``dataset_to_policy_features``). The patched
  policy's ``forward`` / ``select_action`` / ``predict_action_chunk`` append the (normalised) risk
  to the (normalised) state on entry, so the model computes exactly what the default option does.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import OBS_STATE
from torch import nn

from vlaad_plugin.adapters.layers import GatheredRiskLinear

__all__ = [
    "OBS_RISK",
    "OBS_STATE",
    "RISK_FEATURES",
    "SUPPORTED_POLICIES",
    "RiskFeaturePolicyMixin",
    "inject_risk",
    "is_risk_injected",
    "merge_risk_feature",
    "risk_info",
    "risk_parameters",
]

OBS_RISK = "observation.risk"
RISK_FEATURES = (OBS_STATE, OBS_RISK)  # where inject_risk can take the risk from
_ATTR = "_vlaad_risk"
_FEATURE_CLASSES: dict[type, type] = {}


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
        _replace(policy, name, GatheredRiskLinear(base, [n_state], n_state + 1))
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
        _replace(
            policy,
            lin_name,
            GatheredRiskLinear(base, cols, base.in_features + n_obs, activation=act),
        )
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


def is_risk_injected(policy: Any) -> bool:
    """True when ``policy`` was returned by :func:`inject_risk` (or loaded patched)."""
    return risk_info(policy) is not None


def risk_parameters(policy: nn.Module) -> dict[str, nn.Parameter]:
    """The new parameters (leaf names ``risk_*``), by state-dict key."""
    return {n: p for n, p in policy.named_parameters() if n.rpartition(".")[2].startswith("risk_")}


def merge_risk_feature(policy: Any, batch: Mapping[str, Any]) -> dict[str, Any]:
    """``batch`` with ``observation.risk`` (..., 1) appended to ``observation.state`` (..., n).

    What a policy patched with ``feature="observation.risk"`` does on entry. A batch whose state is
    already ``n + 1`` wide (the policy's own inner calls) comes back as it is.
    """
    info = risk_info(policy)
    n, key = int(info["state_dim"]), info["feature"]
    state = batch[OBS_STATE]
    if state.shape[-1] == n + 1:
        return dict(batch)
    if key not in batch:
        raise ValueError(
            f"expected batch[{key!r}] (the risk, shape (..., 1)) beside {OBS_STATE}; add the token "
            f"step (inject_risk_processors(..., feature={key!r}, token=...)) or record it"
        )
    risk = torch.as_tensor(batch[key]).to(device=state.device, dtype=state.dtype)
    if tuple(risk.shape) != (*state.shape[:-1], 1):
        raise ValueError(
            f"expected {key} of shape {(*state.shape[:-1], 1)} for {OBS_STATE} of shape "
            f"{tuple(state.shape)}, got {tuple(risk.shape)}"
        )
    out = {k: v for k, v in batch.items() if k != key}
    out[OBS_STATE] = torch.cat([state, risk], dim=-1)  # (..., n + 1)
    return out


class RiskFeaturePolicyMixin:
    """Entry points of a policy patched with ``feature="observation.risk"``: merge, then run."""

    def forward(self, batch, *args, **kwargs):
        return super().forward(merge_risk_feature(self, batch), *args, **kwargs)

    def select_action(self, batch, *args, **kwargs):
        return super().select_action(merge_risk_feature(self, batch), *args, **kwargs)

    def predict_action_chunk(self, batch, *args, **kwargs):
        return super().predict_action_chunk(merge_risk_feature(self, batch), *args, **kwargs)


def _feature_class(base: type) -> type:
    if base not in _FEATURE_CLASSES:
        _FEATURE_CLASSES[base] = type(
            f"RiskFeature{base.__name__}", (RiskFeaturePolicyMixin, base), {}
        )
    return _FEATURE_CLASSES[base]


def _state_dim(policy: Any) -> int:
    feats = policy.config.input_features
    if OBS_STATE not in feats:
        raise ValueError(
            f"expected an '{OBS_STATE}' input feature to carry the risk, got input features "
            f"{sorted(feats)}; add a state feature before pre-training the policy"
        )
    shape = tuple(feats[OBS_STATE].shape)
    if len(shape) != 1:
        raise ValueError(f"expected a 1-D '{OBS_STATE}' feature, got shape {shape}")
    return shape[0]


def inject_risk(policy: Any, *, feature: str = OBS_STATE, copy_policy: bool = True) -> Any:
    """Return ``policy`` extended with the risk token (outputs identical at init).

    Args:
        policy: a LeRobot ``ACTPolicy`` or ``DiffusionPolicy`` (0.6.1) with an
            ``observation.state`` input feature.
        feature: where the risk arrives: ``"observation.state"`` (its new last element) or
            ``"observation.risk"`` (its own ``(1,)`` feature); see the module docstring.
        copy_policy: deep-copy first (default), so the caller's policy and config stay unchanged.

    Returns:
        The patched policy, new parameters ``*.risk_weight`` (zero), outputs identical to the
        original's in eval mode for every risk value; ``config.input_features`` says where the
        risk goes (state ``(n + 1,)``, or state ``(n,)`` + ``observation.risk`` ``(1,)``). Pair it
        with :func:`~vlaad_plugin.adapters.lerobot.inject_risk_processors` (same ``feature``).
    """
    kind = _policy_type(policy)
    if risk_info(policy) is not None:
        raise ValueError("policy already carries a risk token (inject_risk was applied twice)")
    if feature not in RISK_FEATURES:
        raise ValueError(f"feature: expected one of {RISK_FEATURES}, got {feature!r}")
    if feature != OBS_STATE and feature in policy.config.input_features:
        raise ValueError(f"policy already has an input feature {feature!r} besides the state")
    n_state = _state_dim(policy)
    if copy_policy:
        policy = copy.deepcopy(policy)
    patched = _PATCHERS[kind](policy, n_state)
    if feature == OBS_STATE:
        policy.config.input_features[OBS_STATE] = PolicyFeature(
            type=FeatureType.STATE, shape=(n_state + 1,)
        )
    else:
        policy.config.input_features[feature] = PolicyFeature(type=FeatureType.STATE, shape=(1,))
        policy.__class__ = _feature_class(type(policy))
    setattr(
        policy,
        _ATTR,
        {
            "format": 1,
            "policy_type": kind,
            "state_key": OBS_STATE,
            "state_dim": n_state,
            "risk_index": n_state,
            "feature": feature,
            "patched_modules": patched,
        },
    )
    return policy
