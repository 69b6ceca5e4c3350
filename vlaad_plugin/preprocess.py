"""Frame preprocessing inside the model: uint8 RGB frames in, normalised pixel values out.

Being a module of the scorer, the same code serves training, streaming (once per new frame) and
ONNX export. Resize follows the X-CLIP/VideoMAE processors: shortest edge to `image_size`
(bilinear, antialiased), then a centre crop to a square.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["FramePreprocessor"]


class FramePreprocessor(nn.Module):
    """`(..., H, W, 3)` uint8 → `(..., 3, S, S)` float32 normalised with the checkpoint's mean/std."""

    def __init__(self, image_size: int, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        super().__init__()
        self.image_size = int(image_size)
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
        if (height, width) != (size, size):
            if height <= width:
                new_h, new_w = size, max(size, round(width * size / height))
            else:
                new_h, new_w = max(size, round(height * size / width)), size
            if (new_h, new_w) != (height, width):
                x = F.interpolate(
                    x, size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=True
                )
            top, left = (new_h - size) // 2, (new_w - size) // 2
            x = x[:, :, top : top + size, left : left + size]
        x = x * self.scale + self.shift  # (N, 3, S, S)
        return x.reshape(*lead, 3, size, size)
