"""The LeRobot recipe's closed-loop agent: an ACT policy queried at the frame rate, and its factory.

Inputs: ``observation.image`` — the tick's frame block-averaged to at most `MAX_IMAGE` px
(`policy_image`) — and ``observation.state`` = `STATE_NAMES` (the ego state plus the route's
target point, `route_state`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy

from vlaad_plugin.adapters import lerobot as adapter
from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory
from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.recipes.lerobot.data import STATE_NAMES as _EGO_STATE_NAMES
from vlaad_plugin.recipes.lerobot.data import ego_state
from vlaad_plugin.sim.navigation import route_target_point

__all__ = [
    "CHUNK_SIZE",
    "MAX_IMAGE",
    "STATE_NAMES",
    "ACTAgent",
    "ACTAgentFactory",
    "act_config",
    "load_policy",
    "policy_image",
    "route_state",
]

CHUNK_SIZE = 10  # predicted actions per query (0.5 s); a frame stride of them are executed
MAX_IMAGE = 64  # policy image side at most (pixels)
STATE_NAMES: tuple[str, ...] = (*_EGO_STATE_NAMES, "target_x", "target_y")


def policy_image(frame: np.ndarray, max_side: int = MAX_IMAGE) -> np.ndarray:
    """``(S, S, 3)`` uint8 frame -> ``(s, s, 3)`` uint8 with ``s <= max_side``: the mean of
    ``k x k`` pixel blocks, ``k = ceil(S / max_side)`` (a remainder row/column is dropped).
    The same function feeds the datasets and the closed-loop agent, so both see identical pixels."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"expected an (S, S, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    k = max(1, math.ceil(frame.shape[0] / max_side))
    if k == 1:
        return np.ascontiguousarray(frame)
    s = frame.shape[0] // k
    blocks = frame[: s * k, : s * k].reshape(s, k, s, k, 3).astype(np.float32)
    return np.rint(blocks.mean(axis=(1, 3))).astype(np.uint8)  # (s, s, 3)


def route_state(env: Any) -> np.ndarray:
    """``(5,)`` float32 `STATE_NAMES`: ego state + route target point (ego frame, metres)."""
    return np.concatenate([ego_state(env), route_target_point(env)]).astype(np.float32)


def act_config(image_side: int, *, tiny: bool = False, rates: Rates = DEFAULT_RATES) -> Any:
    """A small ``ACTConfig`` for CPU training: image + `STATE_NAMES` in, 2-D actions out; a query
    every ``rates.frame_stride`` ticks."""
    width = 32 if tiny else 64
    return ACTConfig(
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, image_side, image_side)),
            "observation.state": PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        pretrained_backbone_weights=None,  # offline: no ImageNet download (NOTES.md)
        device="cpu",
        chunk_size=CHUNK_SIZE,
        n_action_steps=rates.frame_stride,
        dim_model=width,
        n_heads=4,
        dim_feedforward=2 * width,
        n_encoder_layers=2,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=16,
    )


class ACTAgent:
    """An ACT policy behind the rollout protocol.

    Every tick the token (if any) is stepped with the frame; every ``n_action_steps`` ticks the policy
    is queried with a fresh observation through its LeRobot pre-processor and the next
    ``n_action_steps`` actions of its chunk fill ACT's own queue (``select_action``).
    """

    def __init__(self, policy: Any, pre: Any, post: Any, token: Any = None) -> None:
        if getattr(policy.config, "temporal_ensemble_coeff", None) is not None:
            raise ValueError(
                "expected an ACT without temporal ensembling (it reads an observation every tick); "
                "this agent queries the policy every n_action_steps ticks"
            )
        self.policy, self.pre, self.post, self.token = policy, pre, post, token
        self.every = int(policy.config.n_action_steps)
        self.image_side = int(policy.config.input_features["observation.image"].shape[-1])
        self._tick, self._batch = 0, None

    def reset(self) -> None:
        self.policy.reset()
        self.pre.reset()
        if self.token is not None:
            self.token.reset()
        self._tick, self._batch = 0, None

    def observation(self, env: Any, frame: np.ndarray, risk: float | None) -> dict[str, Any]:
        image = policy_image(frame, self.image_side)
        if image.shape[0] != self.image_side:
            raise ValueError(
                f"frame {frame.shape} gives a {image.shape[0]} px policy image; the policy was "
                f"trained on {self.image_side} px (run the rollout at the dataset's frame size)"
            )
        state = route_state(env)
        if risk is not None:
            state = np.append(state, np.float32(risk))
        return {
            "observation.image": torch.from_numpy(image).permute(2, 0, 1).float() / 255.0,
            "observation.state": torch.from_numpy(state),
        }

    def act(self, env: Any, frame: np.ndarray) -> np.ndarray:
        risk = None if self.token is None else float(self.token.step(frame))
        if self._tick % self.every == 0:  # ACT's queue is empty: it reads this observation
            self._batch = self.pre(self.observation(env, frame, risk))
        self._tick += 1
        with torch.no_grad():
            action = self.post(self.policy.select_action(self._batch))
        return np.clip(np.asarray(action, np.float32).reshape(2), -1.0, 1.0)


def load_policy(policy_dir: str | os.PathLike, with_token: bool) -> Any:
    """A LeRobot ACT checkpoint in eval mode: risk-injected iff ``with_token`` (else an error)."""
    patched = (Path(policy_dir) / adapter.RISK_MARKER_FILE).is_file()
    if patched != with_token:
        raise ValueError(
            f"{policy_dir}: expected a risk-injected ACT with a scorer and a plain one without, got "
            f"{'a risk-injected' if patched else 'a plain'} checkpoint "
            f"{'with' if with_token else 'without'} a scorer"
        )
    if patched:
        return adapter.from_pretrained(policy_dir)
    policy = ACTPolicy.from_pretrained(str(policy_dir))
    policy.eval()
    return policy


@dataclass(frozen=True)
class ACTAgentFactory(CheckpointAgentFactory):
    """Builds a closed-loop ACT agent; ``policy_dir`` is a LeRobot checkpoint directory
    (`recipes.lerobot.finetune.save_policy`)."""

    def build(self) -> Any:
        policy = load_policy(self.policy_dir, self.scorer_dir is not None)
        pre, post = adapter.load_processors(self.policy_dir)
        return ACTAgent(policy, pre, post, self.token())
