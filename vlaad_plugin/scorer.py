"""VLAADScorer: frozen X-CLIP video encoder → adapter f_p → collision detector f_D.

uint8 frames go in; preprocessing is a submodule, so training, streaming and ONNX export share it.
A scorer saves to a directory: `config.json` (config, decision threshold, provenance, format
version and, when trained here, `frame_stats`: the frames it was trained on, see
`vlaad_plugin.frames`) and `model.safetensors` (every weight, backbone included). Loading is
strict: unknown keys are refused; a checkpoint without `frame_stats` (older ones) loads, and its
token then has nothing to check frames against.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import XCLIPConfig

from . import pretrained
from ._checks import check_uint8_frames
from ._io import atomic_write_bytes
from ._version import __version__
from .backbone import VideoEncoder, freeze, load_xclip
from .config import ScorerConfig
from .frames import FRAME_STATS_KEY, FrameStats
from .preprocess import FramePreprocessor

__all__ = ["VLAADScorer", "lse_pool", "FORMAT", "FORMAT_VERSION"]

FORMAT = "vlaad-scorer"
FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CHECKPOINT_KEYS = (
    "format",
    "format_version",
    "vlaad_plugin_version",
    "config",
    "threshold",
    "provenance",
    FRAME_STATS_KEY,
)
"""The keys a `config.json` may hold (anything else is refused)."""


def lse_pool(snippet_logits: torch.Tensor, gamma: float, dim: int = -1) -> torch.Tensor:
    """Temperature log-sum-exp pooling: `(logsumexp(γ z) − log T) / γ` over `dim`.

    Interpolates between the mean (γ → 0) and the max (γ → ∞) of the snippet logits.
    """
    count = snippet_logits.shape[dim]
    return (torch.logsumexp(gamma * snippet_logits, dim=dim) - math.log(count)) / gamma


class VLAADScorer(nn.Module):
    """Scores clips of K uint8 frames with a collision logit.

    Args:
        config: the architecture (`ScorerConfig.tiny()`, `.embedded()`, `.base()`, ...).
        seed: seeds the random initialisation (backbone and heads) without touching global RNG.
        video_encoder: an existing encoder to use instead of a randomly initialised one (e.g. the
            video path of a loaded X-CLIP checkpoint, see `from_xclip`).
        train_backbone: keep the backbone trainable (the embedded default's backbone training);
            by default it is frozen: `requires_grad=False` and always in eval mode.
    """

    def __init__(
        self,
        config: ScorerConfig,
        seed: int | None = None,
        *,
        video_encoder: VideoEncoder | None = None,
        train_backbone: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(config, ScorerConfig):
            raise TypeError(f"config must be a ScorerConfig, got {type(config).__name__}")
        self.config = config
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.preprocess = FramePreprocessor(
                config.image_size, config.image_mean, config.image_std, config.wide_frames
            )
            self.video_encoder = video_encoder or VideoEncoder(XCLIPConfig(**config.xclip))
            if config.use_adapter:  # f_p: e_v (P) -> adapted embedding in caption space (D)
                self.adapter = nn.Sequential(
                    nn.Linear(config.video_dim, config.adapter_hidden),
                    nn.ReLU(),
                    nn.Linear(config.adapter_hidden, config.text_dim),
                )
            else:
                self.adapter = nn.Identity()
            self.detector = nn.Linear(config.embed_dim, 1)  # f_D: adapted embedding -> logit
        if self.video_encoder.num_frames != config.num_frames:
            raise ValueError(
                f"video encoder takes {self.video_encoder.num_frames} frames, config says {config.num_frames}"
            )
        self.threshold = 0.5
        self.provenance: dict[str, Any] = {}
        self.frame_stats: FrameStats | None = None  # the training frames (None: not recorded)
        self.set_backbone_trainable(train_backbone)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_xclip(
        cls, path: str | Path, seed: int | None = None, **config_overrides: Any
    ) -> VLAADScorer:
        """A scorer on a local X-CLIP checkpoint (frozen), with fresh heads.

        Mean/std come from the checkpoint's `preprocessor_config.json` (ImageNet's for
        `microsoft/xclip-base-patch32`), never hard-coded.
        """
        config = ScorerConfig.from_xclip_dir(path, **config_overrides)
        encoder = VideoEncoder.from_xclip(load_xclip(path))
        scorer = cls(config, seed=seed, video_encoder=encoder)
        scorer.provenance["backbone"] = str(Path(path).resolve())
        return scorer

    def set_backbone_trainable(self, trainable: bool) -> None:
        """Unfreeze (or freeze) the video encoder. Frozen means no grads and always eval mode."""
        self.backbone_trainable = bool(trainable)
        if trainable:
            self.video_encoder.train(self.training)
            for p in self.video_encoder.parameters():
                p.requires_grad_(True)
        else:
            freeze(self.video_encoder)

    def train(self, mode: bool = True) -> VLAADScorer:
        super().train(mode)
        if not self.backbone_trainable:
            self.video_encoder.eval()  # BatchNorm/dropout of a frozen backbone never switch
        return self

    @property
    def device(self) -> torch.device:
        return self.detector.weight.device

    @property
    def num_frames(self) -> int:
        return self.config.num_frames

    # ------------------------------------------------------------------ tensors
    def _frames_tensor(
        self, frames: Any, ranks: tuple[int, ...], what: str, layout: str
    ) -> torch.Tensor:
        check_uint8_frames(frames, ranks, what, layout)
        if isinstance(frames, np.ndarray):
            frames = torch.from_numpy(np.ascontiguousarray(frames))
        return frames.to(self.device)

    def _check_clip_length(self, frames: int, what: str) -> None:
        if frames != self.num_frames:
            raise ValueError(
                f"{what} must have exactly {self.num_frames} frames per clip (the backbone's "
                f"num_frames), got {frames}"
            )

    def pixel_values(self, frames: torch.Tensor) -> torch.Tensor:
        """`(..., H, W, 3)` uint8 tensor → `(..., 3, S, S)` normalised float."""
        return self.preprocess(frames)

    def encode_pixels(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """`(B, K, 3, S, S)` → video embeddings e_v `(B, P)`; no graph when the backbone is frozen."""
        if self.backbone_trainable and torch.is_grad_enabled():
            return self.video_encoder(pixel_values)
        with torch.no_grad():
            return self.video_encoder(pixel_values)

    def head(self, video_embeds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Adapter + detector: e_v `(..., P)` → (adapted `(..., D)`, logits `(...)`)."""
        adapted = self.adapter(video_embeds)
        return adapted, self.detector(adapted).squeeze(-1)

    def logits_from_pixels(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """`(B, K, 3, S, S)` preprocessed clips → logits `(B,)` (RiskToken's cached path)."""
        return self.head(self.encode_pixels(pixel_values))[1]

    def embed_clips(self, clips: Any) -> torch.Tensor:
        """`(B, K, H, W, 3)` uint8 → video embeddings e_v `(B, P)`."""
        clips = self._frames_tensor(clips, (5,), "clips", "(B, K, H, W, 3)")
        self._check_clip_length(clips.shape[1], "clips")
        return self.encode_pixels(self.pixel_values(clips))

    def forward(self, clips: Any) -> torch.Tensor:
        """`(B, K, H, W, 3)` uint8 → collision logits `(B,)`."""
        return self.head(self.embed_clips(clips))[1]

    @torch.inference_mode()
    def score_clips(self, clips: Any) -> torch.Tensor:
        """Inference: `(B, K, H, W, 3)` uint8 → logits `(B,)` (sigmoid gives the probability)."""
        return self.forward(clips)

    @torch.inference_mode()
    def predict_proba(self, clips: Any) -> np.ndarray:
        """`(B, K, H, W, 3)` uint8 → collision probabilities `(B,)` as float32 numpy."""
        return torch.sigmoid(self.forward(clips)).float().cpu().numpy()

    def score_bags(self, bags: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Bags of snippets `(B, T, K, H, W, 3)` uint8 → (snippet logits `(B, T)`, bag logit `(B,)`).

        Snippet logits share f_p and f_D; the bag logit is LSE pooling with γ = `config.mil_gamma`.
        """
        bags = self._frames_tensor(bags, (6,), "bags", "(B, T, K, H, W, 3)")
        batch, snippets = bags.shape[:2]
        self._check_clip_length(bags.shape[2], "bags")
        flat = bags.reshape(batch * snippets, *bags.shape[2:])  # (B*T, K, H, W, 3)
        snippet_logits = self.head(self.encode_pixels(self.pixel_values(flat)))[1].view(
            batch, snippets
        )
        return snippet_logits, lse_pool(snippet_logits, self.config.mil_gamma)

    # ------------------------------------------------------------------ streaming
    def token_backend(self):
        """The torch backend RiskToken uses for this scorer."""
        from ._torch_backend import TorchTokenBackend

        return TorchTokenBackend(self)

    def export_onnx(self, path: str | Path, **kwargs: Any) -> Path:
        """Export to one ONNX graph, uint8 `(B, K, H, W, 3)` → logit, probability.

        Keyword arguments (`frame_size`, `int8`, `opset`, `check`) are those of
        `vlaad_plugin.export.onnx.export_onnx`; run it with `RiskToken.from_onnx(path)`.
        """
        # Optional extra (onnx), imported on call: export sits above the core, so the core never
        # imports it at module level (and `export.onnx` does not import this module: no cycle).
        from .export.onnx import export_onnx

        return export_onnx(self, path, **kwargs)

    # ------------------------------------------------------------------ persistence
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write `config.json` + `model.safetensors` into `directory` (each file atomically)."""
        from safetensors.torch import save

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION)}
        atomic_write_bytes(directory / WEIGHTS_NAME, save(tensors, metadata=meta))
        document = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "vlaad_plugin_version": __version__,
            "config": self.config.to_dict(),
            "threshold": float(self.threshold),
            "provenance": self.provenance,
        }
        if self.frame_stats is not None:
            document[FRAME_STATS_KEY] = self.frame_stats.to_dict()
        atomic_write_bytes(
            directory / CONFIG_NAME, (json.dumps(document, indent=2) + "\n").encode()
        )
        return directory

    @staticmethod
    def read_checkpoint_config(directory: str | Path) -> dict[str, Any]:
        """Read and validate a scorer directory's `config.json` (no torch work)."""
        directory = Path(directory)
        path = directory / CONFIG_NAME
        if not path.is_file():
            raise ValueError(
                f"{directory} is not a VLAAD scorer directory: {CONFIG_NAME} is missing "
                f"(a shipped scorer loads by name: {list(pretrained.names())})"
            )
        try:
            document = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from err
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            found = (
                document.get("format") if isinstance(document, dict) else type(document).__name__
            )
            raise ValueError(f"{path}: expected format {FORMAT!r}, got {found!r}")
        if document.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{path}: unknown format_version {document.get('format_version')!r}; this "
                f"vlaad-plugin {__version__} reads version {FORMAT_VERSION}"
            )
        missing = [k for k in ("config", "threshold") if k not in document]
        if missing:
            raise ValueError(f"{path}: missing keys {missing}")
        unknown = sorted(set(document) - set(CHECKPOINT_KEYS))
        if unknown:
            raise ValueError(f"{path}: unknown keys {unknown}; valid keys: {list(CHECKPOINT_KEYS)}")
        return document

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, device: str | torch.device = "cpu"
    ) -> VLAADScorer:
        """Load a scorer saved by `save_pretrained` (strict: every tensor must match), or a
        shipped one by name (`vlaad_plugin.pretrained.names()`, e.g. ``"highway-embedded"``;
        an existing directory wins). A shipped scorer loaded by name records
        ``provenance["shipped"]`` (name, version) and ``provenance["loaded_as"]``."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        name = pretrained.shipped_name(directory)
        directory = pretrained.resolve(directory) if name else Path(directory)
        document = cls.read_checkpoint_config(directory)
        config = ScorerConfig.from_dict(document["config"])
        weights = directory / WEIGHTS_NAME
        if not weights.is_file():
            raise ValueError(f"{directory}: {WEIGHTS_NAME} is missing")
        try:
            state = load_file(str(weights))
        except (SafetensorError, OSError, ValueError) as err:
            raise ValueError(f"{weights} is not a readable safetensors file: {err}") from err
        scorer = cls(config)
        expected = scorer.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        mismatched = [
            f"{k}: expected {tuple(expected[k].shape)} {expected[k].dtype}, got {tuple(state[k].shape)} {state[k].dtype}"
            for k in sorted(set(expected) & set(state))
            if expected[k].shape != state[k].shape or expected[k].dtype != state[k].dtype
        ]
        if missing or unexpected or mismatched:
            raise ValueError(
                f"{weights} does not match its config: missing {missing[:5]}{'...' if len(missing) > 5 else ''} "
                f"({len(missing)}), unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''} "
                f"({len(unexpected)}), mismatched {mismatched[:5]}"
            )
        bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise ValueError(f"{weights}: non-finite values in {bad[:5]}")
        scorer.load_state_dict(state, strict=True)
        threshold = document["threshold"]
        if not (isinstance(threshold, int | float) and 0.0 <= threshold <= 1.0):
            raise ValueError(
                f"{directory / CONFIG_NAME}: threshold must be a probability in [0, 1], got {threshold!r}"
            )
        scorer.threshold = float(threshold)
        scorer.provenance = dict(document.get("provenance") or {})
        if name:
            scorer.provenance[pretrained.SHIPPED_KEY] = pretrained.shipped_info(name)
            scorer.provenance["loaded_as"] = name
        if document.get(FRAME_STATS_KEY) is not None:
            try:
                scorer.frame_stats = FrameStats.from_dict(document[FRAME_STATS_KEY])
            except (TypeError, ValueError) as err:
                raise ValueError(f"{directory / CONFIG_NAME}: {FRAME_STATS_KEY}: {err}") from err
        return scorer.to(device)
