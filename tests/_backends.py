"""Test-only RiskToken backends shared by the adapter tests."""

import numpy as np

__all__ = ["MeanBackend"]


class MeanBackend:
    """A cheap RiskToken backend (the token's buffering and streams are the real code)."""

    num_frames = 4

    def prepare(self, frames):
        return frames.reshape(len(frames), -1).mean(axis=1, keepdims=True) / 255.0  # (N, 1)

    def score(self, windows):  # (M, K, 1)
        weights = np.arange(1, self.num_frames + 1)[None, :]
        return (windows[..., 0] * weights).sum(axis=1) - 2.0  # (M,)

    def zeros(self, shape, like):
        return np.zeros(shape, dtype=like.dtype)

    def index(self, array):
        return array
