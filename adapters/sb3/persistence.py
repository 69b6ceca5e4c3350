"""Checkpoints of (patched or plain) SB3 models: `config.json` + `policy.safetensors`, no pickle.

SB3's own `model.save` / `ALGO.load` also work on a patched model (the policy and extractor classes
are importable module-level classes), but that zip holds pickled parts; use it only for interop
with SB3 tooling and only load zips you wrote yourself.
"""

from __future__ import annotations

import importlib
import inspect
import json
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch
from gymnasium import spaces
from safetensors.torch import load_file
from safetensors.torch import save as st_save
from stable_baselines3.common.base_class import BaseAlgorithm

from vlaad_plugin._io import atomic_write_bytes

__all__ = ["ALGORITHMS", "from_pretrained", "save_pretrained"]

ALGORITHMS = ("PPO", "A2C", "SAC", "TD3", "DQN")  # the algorithms a checkpoint may name


def _class_name(obj: type) -> str:
    return f"{obj.__module__}:{obj.__qualname__}"


def _resolve(name: str) -> type:
    module, _, qualname = name.partition(":")
    allowed = ("torch.", "stable_baselines3.", "vlaad_plugin.")
    if not module.startswith(allowed):
        raise ValueError(f"expected a class from {allowed}, got {name!r} (refusing to import it)")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _to_json(value: Any) -> Any:
    if isinstance(value, type):
        return {"__class__": _class_name(value)}
    if isinstance(value, dict):
        return {str(k): _to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_json(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"cannot store {type(value).__name__} {value!r} in config.json")


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__class__"}:
            return _resolve(value["__class__"])
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


def _space_to_json(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: _space_to_json(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "low": space.low.tolist(),
            "high": space.high.tolist(),
            "shape": list(space.shape),
            "dtype": str(space.dtype),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist()}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    raise TypeError(f"cannot store a {type(space).__name__} space in config.json")


def _space_from_json(data: dict[str, Any]) -> spaces.Space:
    kind = data["type"]
    if kind == "Dict":
        return spaces.Dict({k: _space_from_json(v) for k, v in data["spaces"].items()})
    if kind == "Box":
        dtype = np.dtype(data["dtype"])
        return spaces.Box(
            np.asarray(data["low"], dtype=dtype), np.asarray(data["high"], dtype=dtype), dtype=dtype
        )
    if kind == "Discrete":
        return spaces.Discrete(data["n"], start=data["start"])
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(data["nvec"])
    if kind == "MultiBinary":
        return spaces.MultiBinary(data["n"])
    raise ValueError(
        f"expected a space type in Dict/Box/Discrete/MultiDiscrete/MultiBinary, got {kind!r}"
    )


_SKIP_HPARAMS = {
    "policy",
    "env",
    "policy_kwargs",
    "device",
    "verbose",
    "tensorboard_log",
    "_init_setup_model",
    "replay_buffer_class",
    "replay_buffer_kwargs",
    "rollout_buffer_class",
    "rollout_buffer_kwargs",
    "action_noise",
    "stats_window_size",
    "supported_action_spaces",
}


def _hyperparameters(model: BaseAlgorithm) -> dict[str, Any]:
    """The algorithm's constructor arguments that are plain values (schedules: their start value)."""
    out: dict[str, Any] = {}
    for name in inspect.signature(type(model).__init__).parameters:
        if name in _SKIP_HPARAMS or name == "self" or not hasattr(model, name):
            continue
        value = getattr(model, name)
        if callable(value) and not isinstance(value, type):
            value = float(value(1.0))
        if hasattr(value, "frequency") and hasattr(value, "unit"):  # TrainFreq
            value = [int(value.frequency), value.unit.value]
        try:
            out[name] = _to_json(value)
        except TypeError:
            continue
    return out


def save_pretrained(model: BaseAlgorithm, directory: str | Path) -> Path:
    """Write a patched model as `config.json` + `policy.safetensors` (no pickle) and return the dir.

    Stored: algorithm, spaces, policy constructor arguments, plain hyperparameters (schedules as
    their start value), the policy weights (and SAC's `log_ent_coef`). Not stored: optimiser
    states, buffers, the env.
    """
    name = type(model).__name__
    if name not in ALGORITHMS:
        raise TypeError(f"expected one of {ALGORITHMS}, got {name}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}  # shared weights (e.g. pi/vf features extractors) are stored once
    seen: dict[tuple[int, tuple[int, ...]], str] = {}
    for key, value in model.policy.state_dict().items():
        ident = (value.untyped_storage().data_ptr() + value.storage_offset(), tuple(value.shape))
        if ident in seen:
            aliases[key] = seen[ident]
            continue
        seen[ident] = key
        tensors[key] = value.detach().cpu().contiguous()
    if getattr(model, "log_ent_coef", None) is not None:
        tensors["__algo__.log_ent_coef"] = model.log_ent_coef.detach().cpu().reshape(1)
    config = {
        "format": "vlaad-sb3-risk/1",
        "algorithm": name,
        "policy_class": _class_name(type(model.policy)),
        "observation_space": _space_to_json(model.observation_space),
        "action_space": _space_to_json(model.action_space),
        "policy_kwargs": _to_json(model.policy_kwargs),
        "hyperparameters": _hyperparameters(model),
        "num_timesteps": int(model.num_timesteps),
        "aliases": aliases,
    }
    atomic_write_bytes(directory / "policy.safetensors", st_save(tensors))
    atomic_write_bytes(directory / "config.json", json.dumps(config, indent=2).encode())
    return directory


def from_pretrained(
    directory: str | Path, env: Any = None, device: str = "cpu", **overrides: Any
) -> BaseAlgorithm:
    """Rebuild a model written by `save_pretrained`, strictly (every key must match).

    Args:
        directory: the checkpoint directory.
        env: optional env with the Dict space to attach.
        device: torch device.
        **overrides: algorithm constructor arguments replacing the stored ones (e.g.
            `learning_rate=1e-4`); unknown names raise.
    """
    directory = Path(directory)
    config = json.loads((directory / "config.json").read_text())
    if config.get("format") != "vlaad-sb3-risk/1":
        raise ValueError(f"expected format 'vlaad-sb3-risk/1', got {config.get('format')!r}")
    if config["algorithm"] not in ALGORITHMS:
        raise ValueError(f"expected an algorithm in {ALGORITHMS}, got {config['algorithm']!r}")
    cls = getattr(stable_baselines3, config["algorithm"])
    accepted = set(inspect.signature(cls.__init__).parameters)
    unknown = sorted(set(overrides) - accepted)
    if unknown:
        raise TypeError(
            f"unknown {cls.__name__} arguments {unknown}; accepted: {sorted(accepted - {'self'})}"
        )
    hparams = {**_from_json(config["hyperparameters"]), **overrides}
    if isinstance(hparams.get("train_freq"), list):
        hparams["train_freq"] = tuple(hparams["train_freq"])
    policy_class = _resolve(config["policy_class"])
    model = cls(policy_class, env=None, device=device, _init_setup_model=False, **hparams)
    model.observation_space = _space_from_json(config["observation_space"])
    model.action_space = _space_from_json(config["action_space"])
    model.policy_kwargs = _from_json(config["policy_kwargs"])
    model.n_envs = 1
    if env is not None:
        venv = model._wrap_env(env, model.verbose)
        model.n_envs = venv.num_envs
    model._setup_model()
    tensors = load_file(str(directory / "policy.safetensors"), device=str(model.device))
    log_ent = tensors.pop("__algo__.log_ent_coef", None)
    for key, source in config.get("aliases", {}).items():
        tensors[key] = tensors[source]
    model.policy.load_state_dict(tensors, strict=True)
    if log_ent is not None and getattr(model, "log_ent_coef", None) is not None:
        with torch.no_grad():
            model.log_ent_coef.copy_(log_ent.reshape(model.log_ent_coef.shape))
    model.num_timesteps = int(config.get("num_timesteps", 0))
    if env is not None:
        model.set_env(venv)
    return model
