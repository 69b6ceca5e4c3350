"""A compact TransFuser++-style driving policy for highway-env.

Structure kept from TF++ (``LidarCenterNet`` with the transformer-decoder head):

* image encoder (small CNN) -> feature-map tokens ``(B, h*w, D)`` + fixed 2-D sine positional
  encoding;
* one global-state token: fixed-normalised speed ⊕ navigation-command one-hot -> MLP + learned
  position embedding ``(B, 1, D)``, appended as the *last* memory token;
* learned queries (``num_waypoints`` path checkpoints + 1 target-speed query) into an
  ``nn.TransformerDecoder`` over that memory;
* GRU path head (per-checkpoint deltas, cumulative sum; ``h0`` from the target point when used) and
  target-speed classification over ``speed_classes``;
* L1 (waypoints) + class-weighted cross-entropy (speed) losses, trained with AdamW (amsgrad).

The forward follows the "decoder pattern" documented in :mod:`vlaad_plugin.adapters.tfpp`, so the
risk token can be injected exactly with :func:`vlaad_plugin.adapters.tfpp.inject_risk`; risk-injected
checkpoints load with :func:`vlaad_plugin.adapters.tfpp.from_pretrained` (policies sit below
adapters and never import them).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from vlaad_plugin._io import atomic_write
from vlaad_plugin.strict import StrictConfig, check_bool, check_float, check_int

__all__ = [
    "CONFIG_NAME",
    "MAX_FRAME_HISTORY",
    "WEIGHTS_NAME",
    "TFPPConfig",
    "TFPPOutput",
    "TFPPStylePolicy",
    "load_state_dict_allowing_risk",
    "read_checkpoint",
    "sine_position_encoding",
]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
MAX_FRAME_HISTORY = 8
"""The most frames `TFPPConfig.frame_history` stacks."""


@dataclass(frozen=True)
class TFPPConfig(StrictConfig):
    """Architecture and loss configuration of :class:`TFPPStylePolicy`.

    Attributes:
        image_size: square input frame side in pixels (frames are ``(S, S, 3)`` uint8).
        encoder_channels: output channels of each stride-2 conv block; the token grid is
            ``image_size / 2**len(encoder_channels)`` on each side.
        d_model: token width D of the memory and queries.
        num_heads: attention heads of the decoder (must divide ``d_model``).
        num_layers: decoder layers.
        dim_feedforward: decoder MLP width.
        dropout: decoder dropout (0.1 in TF++).
        num_waypoints: path checkpoints predicted (ego frame, x forward, y left, metres).
        speed_classes: target-speed class centres in m/s (increasing; TF++ uses [0, 2, 5, 8]).
        speed_class_weights: CE weight per speed class (same length as ``speed_classes``).
        num_commands: size of the navigation-command one-hot.
        speed_mean: fixed normalisation of the ego speed, ``(v - mean) / std``.
        speed_std: see ``speed_mean``; must be > 0.
        state_hidden: hidden width of the global-state MLP.
        gru_hidden: hidden width of the GRU path head.
        use_target_point: if True the forward takes a ``target_point`` (B, 2) that sets the GRU's h0.
        waypoint_scale: metres per unit of the GRU's per-checkpoint delta output (a fixed output
            scale so waypoints ~5 m apart are reached in few optimiser steps).
        waypoint_loss_weight: weight of the L1 waypoint loss.
        speed_loss_weight: weight of the speed CE loss.
        frame_history: camera frames the policy sees per tick, oldest first, one stored row
            (a frame period) apart: 1 (TF++: the current frame only) or ``F`` (a lever of issue
            15, its own cue of motion: ``image`` is then ``(B, F, S, S, 3)``, the frames stacked
            along the channels of the first convolution).
    """

    image_size: int = 128
    encoder_channels: tuple[int, ...] = (32, 64, 96, 128)
    d_model: int = 128
    num_heads: int = 4
    num_layers: int = 3
    dim_feedforward: int = 256
    dropout: float = 0.1
    num_waypoints: int = 8
    speed_classes: tuple[float, ...] = (0.0, 10.0, 15.0, 20.0, 25.0, 30.0)
    speed_class_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    num_commands: int = 4
    speed_mean: float = 20.0
    speed_std: float = 10.0
    state_hidden: int = 64
    gru_hidden: int = 64
    use_target_point: bool = False
    waypoint_scale: float = 4.0
    waypoint_loss_weight: float = 1.0
    speed_loss_weight: float = 1.0
    frame_history: int = 1

    def __post_init__(self) -> None:
        # Lists from JSON become tuples so the config stays hashable-ish and immutable.
        for name in ("encoder_channels", "speed_classes", "speed_class_weights"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
            elif not isinstance(value, tuple):
                raise TypeError(f"TFPPConfig.{name} must be a tuple, got {type(value).__name__}")
        for name in (
            "image_size",
            "d_model",
            "num_heads",
            "num_layers",
            "dim_feedforward",
            "num_waypoints",
            "num_commands",
            "state_hidden",
            "gru_hidden",
        ):
            check_int(self, name, minimum=1)
        if not self.encoder_channels:
            raise ValueError("TFPPConfig.encoder_channels must be non-empty, got ()")
        if any(
            isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in self.encoder_channels
        ):
            raise ValueError(
                f"TFPPConfig.encoder_channels: expected ints >= 1, got {self.encoder_channels!r}"
            )
        stride = 2 ** len(self.encoder_channels)
        if self.image_size % stride:
            raise ValueError(
                f"TFPPConfig.image_size must be a multiple of 2**len(encoder_channels) = {stride}, "
                f"got {self.image_size}"
            )
        if self.d_model % self.num_heads:
            raise ValueError(
                f"TFPPConfig.num_heads must divide d_model = {self.d_model}, got {self.num_heads}"
            )
        if self.d_model % 4:
            raise ValueError(
                f"TFPPConfig.d_model must be a multiple of 4 (2-D sine encoding), got {self.d_model}"
            )
        check_float(self, "dropout", minimum=0.0)
        if not self.dropout < 1.0:
            raise ValueError(f"TFPPConfig.dropout must be in [0, 1), got {self.dropout}")
        if len(self.speed_classes) < 2:
            raise ValueError(
                f"TFPPConfig.speed_classes needs >= 2 classes, got {len(self.speed_classes)}"
            )
        if any(b <= a for a, b in zip(self.speed_classes, self.speed_classes[1:], strict=False)):
            raise ValueError(
                f"TFPPConfig.speed_classes must be strictly increasing, got {self.speed_classes}"
            )
        if len(self.speed_class_weights) != len(self.speed_classes):
            raise ValueError(
                "TFPPConfig.speed_class_weights must have one weight per speed class "
                f"({len(self.speed_classes)}), got {len(self.speed_class_weights)}"
            )
        if any(w < 0 for w in self.speed_class_weights):
            raise ValueError(
                f"TFPPConfig.speed_class_weights must be >= 0, got {self.speed_class_weights}"
            )
        check_float(self, "speed_mean")
        check_float(self, "speed_std", minimum=0.0, inclusive=False)
        check_float(self, "waypoint_scale", minimum=0.0, inclusive=False)
        check_float(self, "waypoint_loss_weight", minimum=0.0)
        check_float(self, "speed_loss_weight", minimum=0.0)
        check_bool(self, "use_target_point")
        check_int(self, "frame_history", minimum=1, maximum=MAX_FRAME_HISTORY)

    @classmethod
    def tiny(cls, **overrides: Any) -> TFPPConfig:
        """A few-thousand-parameter preset for tests (32 px frames, 4x4 tokens)."""
        base = dict(
            image_size=32,
            encoder_channels=(8, 16, 16),
            d_model=32,
            num_heads=2,
            num_layers=2,
            dim_feedforward=64,
            num_waypoints=4,
            state_hidden=16,
            gru_hidden=16,
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def small(cls, **overrides: Any) -> TFPPConfig:
        """A CPU-quick preset for highway-env 128x128 frames (examples, smoke runs)."""
        base = dict(
            encoder_channels=(16, 32, 48, 64),
            d_model=64,
            num_heads=4,
            num_layers=2,
            dim_feedforward=128,
            state_hidden=32,
            gru_hidden=32,
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def default(cls, **overrides: Any) -> TFPPConfig:
        """The preset for highway-env 128x128 frames (8x8 = 64 tokens, as TF++'s BEV grid)."""
        return cls(**overrides)

    @property
    def token_grid(self) -> int:
        """Side of the image-token grid."""
        return self.image_size // 2 ** len(self.encoder_channels)


class TFPPOutput(NamedTuple):
    """Policy outputs."""

    waypoints: torch.Tensor  # (B, W, 2) ego frame, x forward, y left, metres
    speed_logits: torch.Tensor  # (B, C)


def sine_position_encoding(height: int, width: int, dim: int, temperature: float = 10000.0):
    """DETR-style fixed 2-D sine encoding, returned as ``(height * width, dim)`` float32."""
    if dim % 4:
        raise ValueError(f"sine encoding dim must be a multiple of 4, got {dim}")
    quarter = dim // 4
    freqs = temperature ** (torch.arange(quarter, dtype=torch.float64) / quarter)  # (D/4,)
    ys = (torch.arange(height, dtype=torch.float64) + 0.5) / height * 2 * math.pi
    xs = (torch.arange(width, dtype=torch.float64) + 0.5) / width * 2 * math.pi
    y_enc = ys[:, None] / freqs  # (h, D/4)
    x_enc = xs[:, None] / freqs  # (w, D/4)
    y_part = torch.cat([y_enc.sin(), y_enc.cos()], dim=1)[:, None, :].expand(height, width, -1)
    x_part = torch.cat([x_enc.sin(), x_enc.cos()], dim=1)[None, :, :].expand(height, width, -1)
    return torch.cat([y_part, x_part], dim=2).reshape(height * width, dim).float()


class _ImageEncoder(nn.Module):
    def __init__(self, channels: tuple[int, ...], d_model: int, frames: int = 1) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3 * frames
        for out_ch in channels:
            layers += [
                nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(out_ch),
                nn.ReLU(inplace=True),
            ]
            in_ch = out_ch
        self.blocks = nn.Sequential(*layers)
        self.proj = nn.Conv2d(in_ch, d_model, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.blocks(x))  # (B, D, h, w)


class TFPPStylePolicy(nn.Module):
    """TF++-style waypoint + target-speed policy (see module docstring).

    Inputs of :meth:`forward`: ``image`` (B, S, S, 3) uint8 RGB (``(B, F, S, S, 3)``, oldest
    first, with ``config.frame_history = F > 1``); ``speed`` (B,) m/s; ``command``
    (B,) int in ``[0, num_commands)``; ``target_point`` (B, 2) ego-frame metres when
    ``config.use_target_point``. After :func:`vlaad_plugin.adapters.tfpp.inject_risk` the forward
    also takes ``risk`` (B,) in [0, 1].
    """

    #: True for a risk-injected copy (`vlaad_plugin.adapters.tfpp.inject_risk`), whose forward
    #: takes ``risk=``; agents read it without importing the adapter.
    reads_risk: bool = False

    def __init__(self, config: TFPPConfig | None = None, seed: int | None = None) -> None:
        super().__init__()
        if config is None:
            config = TFPPConfig.default()
        if not isinstance(config, TFPPConfig):
            raise TypeError(f"config must be a TFPPConfig, got {type(config).__name__}")
        self.config = config
        if seed is not None:
            torch.manual_seed(seed)
        c = config
        d = c.d_model
        self.image_encoder = _ImageEncoder(c.encoder_channels, d, c.frame_history)
        g = c.token_grid
        self.register_buffer(
            "image_pos_encoding", sine_position_encoding(g, g, d)[None], persistent=False
        )  # (1, g*g, D)
        self.state_encoder = nn.Sequential(
            nn.Linear(1 + c.num_commands, c.state_hidden),
            nn.ReLU(),
            nn.Linear(c.state_hidden, d),
            nn.ReLU(),
        )
        self.state_pos_embed = nn.Parameter(torch.zeros(1, 1, d))
        nn.init.normal_(self.state_pos_embed, std=0.02)
        self.queries = nn.Parameter(torch.zeros(1, c.num_waypoints + 1, d))
        nn.init.normal_(self.queries, std=0.02)
        layer = nn.TransformerDecoderLayer(
            d_model=d,
            nhead=c.num_heads,
            dim_feedforward=c.dim_feedforward,
            dropout=c.dropout,
            activation="relu",
            batch_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, num_layers=c.num_layers)
        self.gru_input = nn.Linear(d, c.gru_hidden)
        if c.use_target_point:
            self.gru_h0 = nn.Linear(2, c.gru_hidden)
        self.gru = nn.GRU(c.gru_hidden, c.gru_hidden, batch_first=True)
        self.waypoint_delta = nn.Linear(c.gru_hidden, 2)
        self.speed_head = nn.Sequential(
            nn.Linear(d, d), nn.ReLU(), nn.Linear(d, len(c.speed_classes))
        )
        self.register_buffer(
            "speed_class_values",
            torch.tensor(c.speed_classes, dtype=torch.float32),
            persistent=False,
        )
        self.register_buffer(
            "speed_class_weight_values",
            torch.tensor(c.speed_class_weights, dtype=torch.float32),
            persistent=False,
        )
        # Index of the global-state token in the memory (the adapter reads it).
        self.state_token_index = -1
        # JSON-serialisable provenance (training hyperparameters, data), saved with the weights.
        self.metadata: dict[str, Any] = {}

    # ---- inputs ---------------------------------------------------------------------------------
    def _check_inputs(self, image, speed, command, target_point):
        c = self.config
        image = torch.as_tensor(image)
        frames = () if c.frame_history == 1 else (c.frame_history,)  # (F,): a frame history
        want = (*frames, c.image_size, c.image_size, 3)
        if image.dtype != torch.uint8:
            raise TypeError(
                f"image must be (B, {', '.join(map(str, want))}) uint8, got {image.dtype} — "
                "already normalised? pass the raw frames"
            )
        if image.ndim != 1 + len(want) or tuple(image.shape[1:]) != want:
            raise ValueError(
                f"image must be (B, {', '.join(map(str, want))}) uint8, got "
                f"{tuple(image.shape)} — channels-first, a frame size other than the config's, or "
                "another frame_history?"
            )
        b = image.shape[0]
        device = self.queries.device
        speed = torch.as_tensor(speed, dtype=torch.float32, device=device).reshape(-1)
        command = torch.as_tensor(command, device=device).reshape(-1)
        if speed.shape[0] != b or command.shape[0] != b:
            raise ValueError(
                f"speed and command must be (B,) = ({b},), got {tuple(speed.shape)} and "
                f"{tuple(command.shape)}"
            )
        if command.dtype.is_floating_point or command.dtype == torch.bool:
            raise TypeError(f"command must be an integer tensor, got {command.dtype}")
        command = command.long()
        if b and (int(command.min()) < 0 or int(command.max()) >= c.num_commands):
            raise ValueError(
                f"command must be in [0, {c.num_commands}), got values in "
                f"[{int(command.min())}, {int(command.max())}]"
            )
        if c.use_target_point:
            if target_point is None:
                raise ValueError("config.use_target_point is True: pass target_point (B, 2)")
            target_point = torch.as_tensor(target_point, dtype=torch.float32, device=device)
            if tuple(target_point.shape) != (b, 2):
                raise ValueError(
                    f"target_point must be (B, 2) = ({b}, 2), got {tuple(target_point.shape)}"
                )
        elif target_point is not None:
            raise ValueError("target_point given but config.use_target_point is False")
        return image.to(device), speed, command, target_point

    # ---- the decoder pattern ----------------------------------------------------------------------
    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B, S, S, 3) uint8 (or (B, F, S, S, 3), oldest first) -> image tokens (B, g*g, D)
        with sine positional encoding."""
        # contiguous(): a bare permute of NHWC frames runs the convs channels-last, whose CPU
        # fp32 weight gradients were off by up to 1.8e-2 (relative) from float64 (NOTES.md).
        if image.ndim == 5:  # (B, F, S, S, 3) -> (B, S, S, F*3): frames side by side in channels
            b, f, h, w, _ = image.shape
            image = image.permute(0, 2, 3, 1, 4).reshape(b, h, w, f * 3)
        x = image.permute(0, 3, 1, 2).contiguous().float().div(255.0).sub(0.5).div(0.25)
        # x: (B, 3F, S, S), NCHW-contiguous
        fmap = self.image_encoder(x)  # (B, D, g, g)
        tokens = fmap.flatten(2).transpose(1, 2)  # (B, g*g, D)
        return tokens + self.image_pos_encoding

    def encode_state(self, speed: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """(B,) speed, (B,) command -> global-state token (B, 1, D)."""
        c = self.config
        speed_n = ((speed - c.speed_mean) / c.speed_std)[:, None]  # (B, 1)
        onehot = F.one_hot(command, c.num_commands).float()  # (B, C)
        state = self.state_encoder(torch.cat([speed_n, onehot], dim=1))  # (B, D)
        return state[:, None, :] + self.state_pos_embed  # (B, 1, D)

    def decode_heads(self, decoded: torch.Tensor, target_point: torch.Tensor | None) -> TFPPOutput:
        """Decoder output (B, W+1, D) -> waypoints (B, W, 2), speed logits (B, C)."""
        c = self.config
        path = decoded[:, : c.num_waypoints]  # (B, W, D)
        speed_feat = decoded[:, c.num_waypoints]  # (B, D)
        if target_point is not None:
            h0 = torch.tanh(self.gru_h0(target_point))[None]  # (1, B, H)
        else:
            h0 = path.new_zeros(1, path.shape[0], c.gru_hidden)
        out, _ = self.gru(self.gru_input(path), h0)  # (B, W, H)
        deltas = self.waypoint_delta(out) * c.waypoint_scale  # (B, W, 2)
        waypoints = torch.cumsum(deltas, dim=1)  # (B, W, 2)
        return TFPPOutput(waypoints, self.speed_head(speed_feat))

    def forward(self, image, speed, command, target_point=None) -> TFPPOutput:
        image, speed, command, target_point = self._check_inputs(
            image, speed, command, target_point
        )
        image_tokens = self.encode_image(image)  # (B, N, D)
        state_token = self.encode_state(speed, command)  # (B, 1, D)
        memory = torch.cat([image_tokens, state_token], dim=1)  # (B, N+1, D), state last
        queries = self.queries.expand(image.shape[0], -1, -1)  # (B, W+1, D)
        decoded = self.decoder(queries, memory)  # (B, W+1, D)
        return self.decode_heads(decoded, target_point)

    # ---- helpers --------------------------------------------------------------------------------
    def target_speed(self, speed_logits: torch.Tensor) -> torch.Tensor:
        """Expected target speed (B,) m/s under the class softmax (TF++'s weighted average)."""
        return speed_logits.softmax(dim=-1) @ self.speed_class_values

    def speed_to_class(self, target_speed: torch.Tensor) -> torch.Tensor:
        """Nearest speed class index (B,) for target speeds (B,) m/s."""
        target_speed = torch.as_tensor(
            target_speed, dtype=torch.float32, device=self.queries.device
        )
        return (target_speed[:, None] - self.speed_class_values[None]).abs().argmin(dim=1)

    def loss(
        self,
        output: TFPPOutput,
        waypoints: torch.Tensor,
        speed_class: torch.Tensor,
        sample_weight: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """L1 on waypoints + class-weighted CE on target-speed classes.

        ``sample_weight`` (B,), optional: each sample's loss times its weight (weights of mean 1
        over a set keep its scale): the L1 becomes ``mean_b(w_b * l1_b)`` and the CE
        ``sum_b(w_b * cw_b * ce_b) / sum_b(cw_b)`` with ``cw`` the class weights, so all-ones
        weights give the unweighted loss.
        """
        c = self.config
        waypoints = torch.as_tensor(waypoints, dtype=torch.float32, device=self.queries.device)
        speed_class = torch.as_tensor(speed_class, device=self.queries.device).long()
        if tuple(waypoints.shape) != tuple(output.waypoints.shape):
            raise ValueError(
                f"target waypoints must be {tuple(output.waypoints.shape)}, got "
                f"{tuple(waypoints.shape)}"
            )
        if sample_weight is None:
            l1 = F.l1_loss(output.waypoints, waypoints)
            ce = F.cross_entropy(
                output.speed_logits, speed_class, weight=self.speed_class_weight_values
            )
        else:
            w = torch.as_tensor(sample_weight, dtype=torch.float32, device=self.queries.device)
            if tuple(w.shape) != (len(speed_class),):
                raise ValueError(
                    f"sample_weight must be ({len(speed_class)},), got {tuple(w.shape)}"
                )
            l1_b = (output.waypoints - waypoints).abs().mean(dim=(1, 2))  # (B,)
            ce_b = F.cross_entropy(output.speed_logits, speed_class, reduction="none")  # (B,)
            cw = self.speed_class_weight_values[speed_class]  # (B,)
            l1 = (w * l1_b).mean()
            ce = (w * cw * ce_b).sum() / cw.sum()
        total = c.waypoint_loss_weight * l1 + c.speed_loss_weight * ce
        return total, {
            "loss": float(total.detach()),
            "l1": float(l1.detach()),
            "ce": float(ce.detach()),
        }

    # ---- persistence ------------------------------------------------------------------------------
    def save_pretrained(
        self, directory: str | os.PathLike, *, metadata: dict[str, Any] | None = None
    ) -> Path:
        """Write ``config.json`` + ``model.safetensors`` (atomically) and return the directory.

        A risk-injected policy also records its injection settings under ``"risk_injection"`` so
        :meth:`from_pretrained` rebuilds the same module. ``metadata`` (JSON-serialisable:
        training hyperparameters, provenance) is stored under ``"metadata"`` and comes back as
        ``policy.metadata``; by default the policy's own ``metadata`` attribute is written.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta: dict[str, Any] = {
            "class": "TFPPStylePolicy",
            "config": self.config.to_dict(),
        }
        if metadata is None:
            metadata = getattr(self, "metadata", None)
        if metadata:
            meta["metadata"] = json.loads(json.dumps(metadata))  # fails early if not JSON
        risk = getattr(self, "risk_injection_settings", None)
        if risk is not None:
            meta["risk_injection"] = dict(risk)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        atomic_write(directory / WEIGHTS_NAME, lambda p: save_file(state, str(p)))
        atomic_write(
            directory / CONFIG_NAME,
            lambda p: p.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n"),
        )
        return directory

    @classmethod
    def from_pretrained(
        cls, directory: str | os.PathLike, *, map_location: str | torch.device = "cpu"
    ) -> TFPPStylePolicy:
        """Load a plain (not risk-injected) directory written by :meth:`save_pretrained`.

        Strict keys, safetensors only. A risk-injected checkpoint (or loading a plain one *into* a
        risk-injected policy) is :func:`vlaad_plugin.adapters.tfpp.from_pretrained`'s job.
        """
        meta, state = read_checkpoint(directory, map_location=map_location)
        if "risk_injection" in meta:
            raise ValueError(
                f"{directory} holds a risk-injected policy; load it with "
                "vlaad_plugin.adapters.tfpp.from_pretrained(directory)"
            )
        policy = cls(TFPPConfig.from_dict(meta["config"]))
        policy.load_state_dict(state, strict=True)
        policy.missing_risk_keys = []
        policy.metadata = dict(meta.get("metadata", {}))
        return policy.to(map_location).eval()


def read_checkpoint(
    directory: str | os.PathLike, *, map_location: str | torch.device = "cpu"
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The validated ``config.json`` and the weights of a :meth:`TFPPStylePolicy.save_pretrained`
    directory (safetensors only): ``(meta, state_dict)``."""
    directory = Path(directory)
    cfg_path = directory / CONFIG_NAME
    if not cfg_path.is_file():
        raise FileNotFoundError(f"expected {cfg_path} (written by save_pretrained), not found")
    meta = json.loads(cfg_path.read_text())
    if meta.get("class") != "TFPPStylePolicy":
        raise ValueError(f"expected a TFPPStylePolicy checkpoint, got class {meta.get('class')!r}")
    unknown = set(meta) - {"class", "config", "risk_injection", "metadata"}
    if unknown:
        raise ValueError(f"unknown keys in {cfg_path}: {sorted(unknown)}")
    return meta, load_file(str(directory / WEIGHTS_NAME), device=str(map_location))


def load_state_dict_allowing_risk(
    module: nn.Module, state_dict: dict[str, torch.Tensor]
) -> list[str]:
    """Load ``state_dict`` strictly except that ``risk_*`` parameters may be missing.

    This is how an unpatched (pretrained) checkpoint goes into a risk-injected policy. Returns the
    missing ``risk_*`` keys; raises ``KeyError`` for any other missing or unexpected key.
    """
    result = module.load_state_dict(state_dict, strict=False)
    bad_missing = [k for k in result.missing_keys if not k.split(".")[0].startswith("risk_")]
    if bad_missing or result.unexpected_keys:
        raise KeyError(
            f"checkpoint does not match the module: missing {bad_missing}, unexpected "
            f"{list(result.unexpected_keys)} (only risk_* parameters may be missing)"
        )
    return list(result.missing_keys)
