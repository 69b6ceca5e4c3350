"""RiskToken's torch backend: per-frame preprocessing once, batched backbone calls."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["TorchTokenBackend"]


class TorchTokenBackend:
    """Runs a `VLAADScorer` for RiskToken. Buffers live on the scorer's device.

    The protocol (shared with the ONNX backend): `num_frames`; `prepare(frames)` turns `(M, H, W,
    3)` uint8 numpy frames into per-frame buffer items `(M, *item)`; `zeros(shape, like)` allocates
    a buffer; `index(array)` converts numpy indices; `score(windows)` maps `(B, K, *item)` to
    float64 numpy logits `(B,)`.
    """

    def __init__(self, scorer) -> None:
        self.scorer = scorer.eval()
        self.num_frames = scorer.num_frames
        self.image_size = scorer.config.image_size

    def prepare(self, frames: np.ndarray) -> torch.Tensor:
        # no_grad, not inference_mode: the result is written in place into the ring buffer.
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.scorer.device)
            return self.scorer.pixel_values(x)  # (M, 3, S, S)

    @staticmethod
    def zeros(shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        return torch.zeros(shape, dtype=like.dtype, device=like.device)

    def index(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, device=self.scorer.device)

    def score(self, windows: torch.Tensor) -> np.ndarray:
        with torch.inference_mode():
            logits = self.scorer.logits_from_pixels(windows)  # (B,)
            return logits.double().cpu().numpy()
