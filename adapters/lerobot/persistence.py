"""Save / load risk-patched LeRobot policies (and their pipelines) with strict key checks.

A patched policy saves in LeRobot's own layout (``config.json`` + ``model.safetensors``, pipelines
beside it) plus ``vlaad_risk.json``, the injection record. Loading an *unpatched* checkpoint
reports only ``risk_*`` as missing; anything else is an error.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)
from safetensors.torch import load_file
from torch import nn

from vlaad_plugin.adapters.lerobot.surgery import (
    OBS_STATE,
    RISK_FEATURES,
    SUPPORTED_POLICIES,
    inject_risk,
    risk_info,
)

__all__ = [
    "RISK_MARKER_FILE",
    "from_pretrained",
    "load_processors",
    "load_state_dict_strict",
    "save_pretrained",
    "write_dir_atomic",
]

RISK_MARKER_FILE = "vlaad_risk.json"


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
        return ACTPolicy
    if kind == "diffusion":  # local: Diffusion needs the optional diffusers package
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        return DiffusionPolicy
    raise ValueError(f"expected policy type in {list(SUPPORTED_POLICIES)}, got {kind!r}")


def write_dir_atomic(directory: str | Path, fill: Callable[[Path], None]) -> None:
    """Fill a fresh sibling temp dir with ``fill(tmp)``, then swap it in for ``directory``.

    Readers see the old directory or the new one, never a half-written one.
    """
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

    write_dir_atomic(Path(directory), fill)
    return Path(directory)


def from_pretrained(
    directory: str | Path, *, device: str | None = None, feature: str | None = None
) -> Any:
    """Load a patched policy, strictly.

    * A directory written by :func:`save_pretrained` loads with no missing or unexpected keys,
      with the risk where it was injected (its record's ``feature``).
    * A plain LeRobot ACT / Diffusion checkpoint is loaded and patched with ``feature`` (default
      ``"observation.state"``): only ``risk_*`` are missing (zero-initialised), so the result
      behaves exactly like the checkpoint.

    The policy is returned in eval mode (LeRobot's convention).
    """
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
        feature = _unpatch_config(cfg, info, feature)
    policy = _policy_class(cfg.type)(cfg)
    policy = inject_risk(policy, feature=feature or OBS_STATE, copy_policy=False)
    missing = _load_safetensors_strict(policy, directory / "model.safetensors")
    if info is not None and missing:
        raise ValueError(f"patched checkpoint {directory} lacks {missing}")
    policy.to(cfg.device)
    policy.eval()
    return policy


def _unpatch_config(cfg: Any, info: dict[str, Any], feature: str | None) -> str:
    """Check a patched checkpoint's record against its config and give ``cfg`` the unpatched
    features back (the policy is then built as the original was and patched again)."""
    if info.get("format") != 1 or info.get("policy_type") != cfg.type:
        raise ValueError(f"unsupported {RISK_MARKER_FILE}: {info} for policy type {cfg.type}")
    saved = info.get("feature", OBS_STATE)  # records before the feature option: the state
    if saved not in RISK_FEATURES or feature not in (None, saved):
        raise ValueError(f"{RISK_MARKER_FILE} says feature {saved!r}; got feature={feature!r}")
    n = int(info["state_dim"])
    want = {OBS_STATE: (n + 1,)} if saved == OBS_STATE else {OBS_STATE: (n,), saved: (1,)}
    got = {k: tuple(cfg.input_features[k].shape) for k in want if k in cfg.input_features}
    if got != want:
        raise ValueError(
            f"config.json input shapes {got} do not match {RISK_MARKER_FILE} state_dim {n} + risk "
            f"as {saved!r} (expected {want})"
        )
    cfg.input_features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(n,))
    if saved != OBS_STATE:
        del cfg.input_features[saved]  # inject_risk adds it again
    return saved


def load_processors(directory: str | Path, *, token: Any = None) -> tuple[Any, Any]:
    """Load the pipelines saved beside a patched policy; ``token`` fills the risk step."""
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
