"""Scorer configuration: a frozen, validated dataclass that imports neither torch nor transformers.

The backbone architecture is carried as the keyword arguments of a `transformers.XCLIPConfig`
(`xclip`), so any X-CLIP checkpoint — or a tiny random one for tests — is described by the same
object, and `config.json` of a saved scorer is plain JSON.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlaad_plugin._checks import check_number
from vlaad_plugin.strict import StrictConfig, check_bool, check_choice, check_int

__all__ = ["ScorerConfig", "IMAGENET_MEAN", "IMAGENET_STD", "CLIP_MEAN", "CLIP_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

TEXT_ENCODERS = ("xclip", "minilm")
WIDE_FRAME_RULES = ("letterbox", "fold")  # how a non-square frame becomes a square input
MINILM_DIM = 384


def _small_xclip(image_size: int, hidden: int, layers: int, heads: int, projection: int) -> dict:
    """Keyword arguments of a small `XCLIPConfig` (the vision tower sized by the arguments)."""
    return {
        "projection_dim": projection,
        "prompt_layers": 1,
        "prompt_num_attention_heads": 2,
        "vision_config": {
            "image_size": image_size,
            "patch_size": 16,
            "hidden_size": hidden,
            "intermediate_size": 2 * hidden,
            "num_hidden_layers": layers,
            "num_attention_heads": heads,
            "mit_hidden_size": projection,
            "mit_intermediate_size": 2 * projection,
            "mit_num_hidden_layers": 1,
            "mit_num_attention_heads": 2,
            "num_frames": 8,
        },
        "text_config": {
            # Tiny vocabulary: X-CLIP pools the text at the argmax token id, so EOS must be the
            # largest id (NOTES.md).
            "vocab_size": 100,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "max_position_embeddings": 32,
            "bos_token_id": 98,
            "eos_token_id": 99,
            "pad_token_id": 0,
        },
    }


@dataclass(frozen=True)
class ScorerConfig(StrictConfig):
    """Everything needed to rebuild a `VLAADScorer` (weights aside).

    Attributes:
        xclip: keyword arguments of `transformers.XCLIPConfig` (vision + text + projection).
        image_mean: per-channel mean used to normalise frames (the checkpoint's own).
        image_std: per-channel std used to normalise frames.
        adapter_hidden: hidden width of the adapter MLP `f_p` (paper: 256).
        text_encoder: caption space the adapter is aligned to: "xclip" (the checkpoint's text
            tower, `projection_dim` wide) or "minilm" (all-MiniLM-L6-v2, 384 wide).
        use_adapter: False is the "w/o adapter" ablation (detector on the frozen embedding).
        mil_gamma: LSE pooling temperature γ for bags of snippets (paper: 10).
        snippet_stride: frames between the starts of consecutive snippets of a bag.
        wide_frames: how a non-square frame becomes the square model input (`vlaad_plugin.
            preprocess`): "letterbox" (resized, padded black) or "fold" (a wide strip cut into
            pieces stacked top to bottom, then letterboxed: a 150x600 stock highway-env frame
            fills the whole input instead of a quarter). Square frames are resized either way.
    """

    xclip: dict[str, Any] = field(default_factory=lambda: _small_xclip(64, 64, 2, 2, 64))
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD
    adapter_hidden: int = 256
    text_encoder: str = "xclip"
    use_adapter: bool = True
    mil_gamma: float = 10.0
    snippet_stride: int = 4
    wide_frames: str = "letterbox"

    def __post_init__(self) -> None:
        if not isinstance(self.xclip, dict):
            raise TypeError(
                f"ScorerConfig.xclip: expected a dict of XCLIPConfig kwargs, "
                f"got {type(self.xclip).__name__}"
            )
        vision = self.xclip.get("vision_config")
        if not isinstance(vision, dict):
            raise ValueError(
                "ScorerConfig.xclip: expected xclip['vision_config'] to be a dict "
                "(XCLIPVisionConfig kwargs)"
            )
        # Freeze a private deep copy so callers mutating their dict cannot change this config.
        object.__setattr__(self, "xclip", copy.deepcopy(self.xclip))
        for name in ("image_mean", "image_std"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ValueError(
                    f"ScorerConfig.{name}: expected 3 finite floats, got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, value)
        if min(self.image_std) <= 0:
            raise ValueError(
                f"ScorerConfig.image_std: expected > 0 per channel, got {self.image_std}"
            )
        check_int(self, "adapter_hidden", minimum=1)
        check_choice(self, "text_encoder", TEXT_ENCODERS)
        check_choice(self, "wide_frames", WIDE_FRAME_RULES)
        check_bool(self, "use_adapter")
        # Type kept (int stays int): the config is stored in checkpoints as it was given.
        check_number(self, "mil_gamma", minimum=0.0, inclusive=False)
        check_int(self, "snippet_stride", minimum=1)
        for key, minimum in (("num_frames", 1), ("image_size", 16)):
            value = self.vision.get(key, 8 if key == "num_frames" else 224)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(
                    f"ScorerConfig.xclip: expected vision_config.{key} to be an int >= {minimum}, "
                    f"got {value!r}"
                )

    # ------------------------------------------------------------------ derived sizes
    @property
    def vision(self) -> dict[str, Any]:
        return self.xclip["vision_config"]

    @property
    def num_frames(self) -> int:
        """Frames per clip: X-CLIP accepts exactly this many."""
        return int(self.vision.get("num_frames", 8))

    @property
    def image_size(self) -> int:
        return int(self.vision.get("image_size", 224))

    @property
    def video_dim(self) -> int:
        """Width of the video embedding e_v (X-CLIP's projection_dim)."""
        return int(self.xclip.get("projection_dim", 512))

    @property
    def text_dim(self) -> int:
        """Width of the caption embedding the adapter output is aligned to."""
        return MINILM_DIM if self.text_encoder == "minilm" else self.video_dim

    @property
    def embed_dim(self) -> int:
        """Width of the detector's input (adapted embedding, or e_v without the adapter)."""
        return self.text_dim if self.use_adapter else self.video_dim

    # ------------------------------------------------------------------ presets
    @classmethod
    def tiny(cls, **overrides: Any) -> ScorerConfig:
        """Tiny random X-CLIP (64 px, hidden 64, 2 layers): for tests, ~ms per clip on CPU."""
        return cls(**{"xclip": _small_xclip(64, 64, 2, 2, 64), **overrides})

    @classmethod
    def embedded(cls, **overrides: Any) -> ScorerConfig:
        """The offline default backbone: a small X-CLIP on 128 px frames, MiniLM caption space."""
        defaults = {"xclip": _small_xclip(128, 128, 4, 4, 128), "text_encoder": "minilm"}
        return cls(**{**defaults, **overrides})

    @classmethod
    def base(cls, **overrides: Any) -> ScorerConfig:
        """The `microsoft/xclip-base-patch32` architecture (random weights unless loaded)."""
        return cls(
            **{
                "xclip": {
                    "projection_dim": 512,
                    "vision_config": {"patch_size": 32},
                    "text_config": {},
                },
                **overrides,
            }
        )

    @classmethod
    def from_xclip_dir(cls, path: str | Path, **overrides: Any) -> ScorerConfig:
        """Config of a local X-CLIP checkpoint: its `config.json` and `preprocessor_config.json`."""
        path = Path(path)
        cfg_file = path / "config.json"
        if not cfg_file.is_file():
            raise ValueError(f"{path} is not an X-CLIP checkpoint directory: no config.json")
        raw = json.loads(cfg_file.read_text())
        if raw.get("model_type") != "xclip":
            raise ValueError(
                f"{cfg_file}: expected model_type 'xclip', got {raw.get('model_type')!r}"
            )
        keep = {
            "projection_dim",
            "prompt_layers",
            "prompt_alpha",
            "prompt_hidden_act",
            "prompt_num_attention_heads",
            "prompt_attention_dropout",
            "prompt_projection_dropout",
            "logit_scale_init_value",
            "vision_config",
            "text_config",
        }
        xclip = {k: v for k, v in raw.items() if k in keep}
        kwargs: dict[str, Any] = {"xclip": xclip}
        pre = path / "preprocessor_config.json"
        if pre.is_file():
            pre_raw = json.loads(pre.read_text())
            if "image_mean" in pre_raw and "image_std" in pre_raw:
                kwargs["image_mean"] = tuple(pre_raw["image_mean"])
                kwargs["image_std"] = tuple(pre_raw["image_std"])
        return cls(**{**kwargs, **overrides})
