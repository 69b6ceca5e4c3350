"""Frame preprocessing inside the model: uint8 RGB frames in, normalised pixel values out.

Being a module of the scorer, the same code serves training, streaming (once per new frame) and
ONNX export, so training and the token always see a frame alike.

- Square frames (the project's render): resized to `image_size` (bilinear, antialiased), as the
  X-CLIP/VideoMAE processors do.
- Non-square frames (stock highway-env renders: 150×600) follow the checkpoint's `wide_frames`
  rule (`ScorerConfig.wide_frames`):

  - ``"letterbox"``: the longest edge is resized to `image_size` keeping the aspect ratio, and
    the short side is padded with black (uint8 0) equally on both sides. A centre crop (the
    processors' rule) would cut a 150×600 frame down to its middle 150×150 and drop the ego,
    which highway-env puts at 30 % from the left. A 4:1 strip then fills a quarter of the input
    (at 128 px, a car is about 6×2 pixels).
  - ``"fold"``: a frame at least ~2.25 times wider than tall is first cut into ``r`` equal pieces
    left to right, stacked top to bottom (``r = round(sqrt(W / H))``; the last piece padded black
    on the right when ``W`` does not divide), then letterboxed. A 150×600 strip becomes a 300×300
    square: the whole input, every pixel kept, each car drawn twice as large as letterboxed.
    Narrower and tall frames are letterboxed as above.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vlaad_plugin.config import WIDE_FRAME_RULES

__all__ = ["FramePreprocessor", "fold_rows", "fold", "letterbox"]


def letterbox(x: torch.Tensor, size: int) -> torch.Tensor:
    """`(N, 3, H, W)` float → `(N, 3, size, size)`: longest edge to ``size``, black bands."""
    height, width = int(x.shape[-2]), int(x.shape[-1])
    scale = size / max(height, width)
    new_h, new_w = max(1, round(height * scale)), max(1, round(width * scale))
    if (new_h, new_w) != (height, width):
        x = F.interpolate(
            x, size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=True
        )
    top, left = (size - new_h) // 2, (size - new_w) // 2
    return F.pad(x, (left, size - new_w - left, top, size - new_h - top))  # zeros: black


def fold_rows(height: int, width: int) -> int:
    """Rows the ``"fold"`` rule cuts an ``H x W`` frame into (1: the frame is not folded)."""
    return max(1, round(math.sqrt(width / height)))


def fold(x: torch.Tensor, rows: int) -> torch.Tensor:
    """`(N, C, H, W)` → `(N, C, rows·H, ceil(W / rows))`: the width cut into ``rows`` pieces, left
    to right, stacked top to bottom; the last piece padded with zeros (black) on the right."""
    if rows == 1:
        return x
    width = int(x.shape[-1])
    piece = -(-width // rows)  # ceil
    x = F.pad(x, (0, rows * piece - width))  # (N, C, H, rows·piece)
    return torch.cat(torch.split(x, piece, dim=-1), dim=-2)  # (N, C, rows·H, piece)


class FramePreprocessor(nn.Module):
    """`(..., H, W, 3)` uint8 → `(..., 3, S, S)` float32 normalised with the checkpoint's mean/std."""

    def __init__(
        self,
        image_size: int,
        mean: tuple[float, ...],
        std: tuple[float, ...],
        wide_frames: str = "letterbox",
    ) -> None:
        super().__init__()
        if wide_frames not in WIDE_FRAME_RULES:
            raise ValueError(f"wide_frames must be one of {WIDE_FRAME_RULES}, got {wide_frames!r}")
        self.image_size = int(image_size)
        self.wide_frames = wide_frames
        # Folded into one affine map: x_norm = x_uint8 * scale + shift.
        mean_t = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
        std_t = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
        self.register_buffer("scale", 1.0 / (255.0 * std_t), persistent=False)
        self.register_buffer("shift", -mean_t / std_t, persistent=False)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        lead = frames.shape[:-3]
        height, width = int(frames.shape[-3]), int(frames.shape[-2])
        x = frames.reshape(-1, height, width, 3).permute(0, 3, 1, 2).float()  # (N, 3, H, W)
        size = self.image_size
        if height == width:
            if height != size:
                x = F.interpolate(
                    x, size=(size, size), mode="bilinear", align_corners=False, antialias=True
                )
        else:
            if self.wide_frames == "fold":
                x = fold(x, fold_rows(height, width))  # (N, 3, r·H, ceil(W / r))
            x = letterbox(x, size)  # (N, 3, S, S)
        x = x * self.scale + self.shift  # (N, 3, S, S)
        return x.reshape(*lead, 3, size, size)
