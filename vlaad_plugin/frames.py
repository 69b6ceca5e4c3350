"""Which frames a scorer was trained on, and a cheap check that arriving frames look like them.

A scorer only knows the camera it was trained on (today: `vlaad_plugin.sim`'s 128-px top-down
render). Its checkpoint records `FrameStats` (``config.json`` key ``frame_stats``, versioned): the
frame size, per-channel mean/std of the raw uint8 frames, the spread of per-frame means/stds, and
the mean and diagonal spread of the training windows' video embeddings. `FrameCheck` compares a
token's arriving frames against them on the first frames after a reset and then every
`FrameCheckConfig.every_frames` frames; it reports once per token with a `ForeignFramesWarning`
(or a `ValueError`, or nothing: ``on_foreign``).

What counts as foreign (thresholds measured on the quick demo's VLAAD-MIL scorer, README
"Cameras"): another frame size or aspect ratio (a non-square frame is letterboxed or folded into
the square model input, `ScorerConfig.wide_frames`, so its cars are drawn at another scale than
in training); a per-frame channel mean or std more than `colour_z` = 6 training standard
deviations (floored at 2 grey levels) from the training frames' (held-out seeds reach 2.5 / 4.0;
uniform noise 11 / 7.7; a smooth photo-like frame 34);
a window embedding whose normalised distance to the training mean exceeds `embedding_ratio` =
1.3 times the largest training window's (held-out seeds: 0.99x; noise 1.7x; photo-like 2.5x).
Not caught: a stock highway-env render resized to the training size by the user — same palette,
in-range embeddings — though the scorer is just as lost on it.

A scorer trained on several cameras (``vlaad collect --camera mixed``: the sim render and
stock highway-env renders) records one *family* per camera (`FrameStats.families`, version 2):
size and colour statistics of each, and one embedding summary over all training windows. Frames
pass the pixel checks when they match any family (size, aspect and colours of the same family);
single-family (version 1) records read and check as before.

numpy only (no torch): the token and the ONNX runtime import this module.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from .strict import StrictConfig, check_float, check_int

__all__ = [
    "FRAME_STATS_KEY",
    "FRAME_STATS_VERSION",
    "ON_FOREIGN",
    "SD_FLOOR",
    "ForeignFramesWarning",
    "FrameStats",
    "FrameCheckConfig",
    "FrameCheck",
    "frame_moments",
    "colour_scores",
    "embedding_scores",
    "frame_stats_of",
]

FRAME_STATS_KEY = "frame_stats"
"""The key of a scorer checkpoint's `config.json` (and, as ``vlaad.frame_stats``, ONNX metadata)."""
FRAME_STATS_VERSION = 2
"""Written when a record has several families; single-family records stay version 1."""
FRAME_STATS_VERSIONS = (1, 2)
ON_FOREIGN = ("warn", "error", "ignore")
"""What a token does on foreign frames: warn once, raise ValueError at each failing check, nothing."""
SD_FLOOR = 2.0  # grey levels: the smallest spread of a per-frame channel mean/std we trust
EMBED_SD_FLOOR = 1e-6


class ForeignFramesWarning(UserWarning):
    """Arriving frames differ from the frames the scorer was trained on; risk may be meaningless."""


def frame_moments(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame, per-channel mean and std `(N, 3)` of `(N, H, W, 3)` uint8 frames.

    Pixels are subsampled on a grid (~64 per side) so a check costs well under a millisecond
    whatever the camera's resolution; training statistics use the same function.
    """
    height, width = frames.shape[1:3]
    step = max(1, min(height, width) // 64)
    grid = frames[:, ::step, ::step].reshape(len(frames), -1, 3).astype(np.float32)  # (N, P, 3)
    return grid.mean(1, dtype=np.float64), grid.std(1, dtype=np.float64)


def _tuple(values: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1))


@dataclasses.dataclass(frozen=True)
class FrameStats(StrictConfig):
    """The frames a scorer was trained on (stored in its checkpoint; see the module docstring).

    Attributes:
        version: 1, or `FRAME_STATS_VERSION` (2) for a record with families.
        source: what the frames are, for messages ("top-down renders of vlaad_plugin.sim").
        frame_height / frame_width: the training frame size.
        frames: how many training frames the pixel statistics come from.
        channel_mean / channel_std: per-channel mean / std over all those pixels (uint8 levels).
        frame_mean_std: spread over frames of each frame's channel means (their mean is
            ``channel_mean``).
        frame_std_mean / frame_std_std: mean and spread over frames of each frame's channel stds.
        embeddings: how many training windows the embedding summary comes from (0: none).
        embedding_mean / embedding_std: per-dimension mean and std of their video embeddings.
        embedding_score_max: the largest `embedding_scores` among them.
        families: with several training cameras, one pixel-only record per camera (the
            fields above then describe the largest family, the embedding summary all windows);
            empty for a single camera.
    """

    source: str
    frame_height: int
    frame_width: int
    frames: int
    channel_mean: tuple[float, ...]
    channel_std: tuple[float, ...]
    frame_mean_std: tuple[float, ...]
    frame_std_mean: tuple[float, ...]
    frame_std_std: tuple[float, ...]
    embeddings: int = 0
    embedding_mean: tuple[float, ...] = ()
    embedding_std: tuple[float, ...] = ()
    embedding_score_max: float = 0.0
    version: int = 1
    families: tuple[FrameStats, ...] = ()

    def __post_init__(self) -> None:
        check_int(self, "version", minimum=1)
        if self.version not in FRAME_STATS_VERSIONS:
            raise ValueError(
                f"FrameStats.version: this vlaad-plugin reads versions "
                f"{list(FRAME_STATS_VERSIONS)}, got {self.version!r}"
            )
        self._check_families()
        if not isinstance(self.source, str) or not self.source:
            raise TypeError(f"FrameStats.source: expected a non-empty str, got {self.source!r}")
        for name in ("frame_height", "frame_width", "frames"):
            check_int(self, name, minimum=1)
        check_int(self, "embeddings", minimum=0)
        check_float(self, "embedding_score_max", minimum=0.0)
        for f in dataclasses.fields(self):
            if f.name.startswith(
                ("channel_", "frame_mean", "frame_std", "embedding_m", "embedding_st")
            ):
                value = getattr(self, f.name)
                if not isinstance(value, list | tuple) or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                    for v in value
                ):
                    raise TypeError(f"FrameStats.{f.name}: expected finite numbers, got {value!r}")
                object.__setattr__(self, f.name, _tuple(value))
                if f.name.startswith(("channel_", "frame_")) and len(value) != 3:
                    raise ValueError(f"FrameStats.{f.name}: expected 3 channels, got {len(value)}")
        if len(self.embedding_mean) != len(self.embedding_std):
            raise ValueError(
                "FrameStats: embedding_mean and embedding_std differ in length "
                f"({len(self.embedding_mean)} vs {len(self.embedding_std)})"
            )

    def _check_families(self) -> None:
        if not isinstance(self.families, list | tuple):
            raise TypeError(f"FrameStats.families: expected a list, got {self.families!r}")
        families = tuple(
            FrameStats.from_dict(f) if isinstance(f, dict) else f for f in self.families
        )
        object.__setattr__(self, "families", families)
        for f in families:
            if not isinstance(f, FrameStats) or f.families or f.embeddings:
                raise ValueError(
                    f"FrameStats.families: expected pixel-only single-family records, got {f!r:.80}"
                )
        if families and self.version < 2:
            raise ValueError(
                f"FrameStats: families need version 2, got version {self.version} with "
                f"{len(families)} families"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON; ``families`` only when there are several (version 1 records as before)."""
        d = super().to_dict()
        if self.families:
            d["families"] = [f.to_dict() for f in self.families]
        else:
            del d["families"]
        return d

    @property
    def all_families(self) -> tuple[FrameStats, ...]:
        """Every camera family (a single-family record is its own one family)."""
        return self.families or (self,)

    @classmethod
    def measure_families(cls, families: Any, embeddings: np.ndarray | None = None) -> FrameStats:
        """Statistics of several cameras' training frames and all their window embeddings.

        Args:
            families: ``(source, frames (N, H, W, 3) uint8)`` pairs, one per camera; frames of
                different sizes must be different families.
            embeddings: `(M, P)` video embeddings of the training windows of every camera.

        Returns:
            A single-family (version 1) record for one family; else a version 2 record whose
            top-level fields describe the largest family and whose ``families`` list them all.
        """
        families = list(families)
        if not families:
            raise ValueError("measure_families: expected at least one (source, frames) family")
        if len(families) == 1:
            source, frames = families[0]
            return cls.measure(frames, embeddings, source=source)
        parts = tuple(cls.measure(frames, source=source) for source, frames in families)
        main = max(range(len(parts)), key=lambda i: parts[i].frames)
        top = cls.measure(families[main][1], embeddings, source=families[main][0])
        return dataclasses.replace(top, families=parts, version=FRAME_STATS_VERSION)

    @classmethod
    def measure(
        cls, frames: np.ndarray, embeddings: np.ndarray | None = None, *, source: str
    ) -> FrameStats:
        """Statistics of training frames `(N, H, W, 3)` uint8 and their window embeddings `(M, P)`."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
            raise ValueError(
                f"frames must be (N, H, W, 3) uint8, got {frames.dtype} {frames.shape}"
            )
        means, stds = frame_moments(frames)  # (N, 3) each
        pooled_mean = means.mean(0)
        pooled_std = np.sqrt((stds**2 + means**2).mean(0) - pooled_mean**2)
        kwargs: dict[str, Any] = {}
        if embeddings is not None and len(embeddings):
            emb = np.asarray(embeddings, dtype=np.float64)  # (M, P)
            mean, std = emb.mean(0), np.maximum(emb.std(0), EMBED_SD_FLOOR)
            kwargs = {
                "embeddings": len(emb),
                "embedding_mean": _tuple(mean),
                "embedding_std": _tuple(std),
                "embedding_score_max": float(_scores(emb, mean, std).max()),
            }
        return cls(
            source=source,
            frame_height=int(frames.shape[1]),
            frame_width=int(frames.shape[2]),
            frames=len(frames),
            channel_mean=_tuple(pooled_mean),
            channel_std=_tuple(pooled_std),
            frame_mean_std=_tuple(means.std(0)),
            frame_std_mean=_tuple(stds.mean(0)),
            frame_std_std=_tuple(stds.std(0)),
            **kwargs,
        )

    def describe(self) -> str:
        """E.g. "128×128 top-down renders of vlaad_plugin.sim" (families joined by " and ")."""
        if self.families:
            return " and ".join(f.describe() for f in self.families)
        return f"{self.frame_height}×{self.frame_width} {self.source}"

    def families_for(self, height: int, width: int) -> tuple[FrameStats, ...]:
        """The families of frames ``height × width`` (every family if none has that size)."""
        same = tuple(
            f for f in self.all_families if (f.frame_height, f.frame_width) == (height, width)
        )
        return same or self.all_families


def colour_scores(stats: FrameStats, frames: np.ndarray) -> np.ndarray:
    """Per frame `(N,)`: the largest channel mean/std z-score against the nearest family of the
    same size (`FrameStats.families_for`), in training standard deviations (floored)."""
    means, stds = frame_moments(frames)  # (N, 3) each
    best = None
    for f in stats.families_for(*frames.shape[1:3]):
        z_mean = np.abs(means - f.channel_mean) / np.maximum(f.frame_mean_std, SD_FLOOR)
        z_std = np.abs(stds - f.frame_std_mean) / np.maximum(f.frame_std_std, SD_FLOOR)
        z = np.maximum(z_mean.max(1), z_std.max(1))  # (N,)
        best = z if best is None else np.minimum(best, z)
    return best


def _scores(embeddings: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    return np.sqrt((((embeddings - mean) / std) ** 2).mean(-1))


def embedding_scores(stats: FrameStats, embeddings: np.ndarray) -> np.ndarray:
    """Normalised distance `(M,)` of embeddings `(M, P)` to the training mean (RMS of z-scores)."""
    mean = np.asarray(stats.embedding_mean)
    std = np.asarray(stats.embedding_std)
    return _scores(np.asarray(embeddings, dtype=np.float64), mean, std)


@dataclasses.dataclass(frozen=True)
class FrameCheckConfig(StrictConfig):
    """When and how strictly a token checks its frames (defaults measured, see module docstring).

    Attributes:
        first_frames: frame arrivals checked after each full reset (one window's worth).
        every_frames: afterwards, every this many frame arrivals (20: every 5 s at 4 Hz).
        aspect_tolerance: relative aspect-ratio difference still accepted.
        colour_z: per-frame channel mean/std z-score beyond which frames are foreign.
        embedding_ratio: embedding score beyond this times the training maximum is foreign.
        max_streams: at most this many streams' windows are embedded per check.
    """

    first_frames: int = 8
    every_frames: int = 20
    aspect_tolerance: float = 0.05
    colour_z: float = 6.0
    embedding_ratio: float = 1.3
    max_streams: int = 2

    def __post_init__(self) -> None:
        check_int(self, "first_frames", minimum=1)
        check_int(self, "every_frames", minimum=1)
        check_float(self, "aspect_tolerance", minimum=0.0)
        check_float(self, "colour_z", minimum=0.0, inclusive=False)
        check_float(self, "embedding_ratio", minimum=0.0, inclusive=False)
        check_int(self, "max_streams", minimum=1)


def frame_stats_of(backend: Any) -> FrameStats | None:
    """The `FrameStats` behind a token backend (torch: its scorer's; ONNX: the file's), or None."""
    stats = getattr(backend, "frame_stats", None)
    if stats is None:
        stats = getattr(getattr(backend, "scorer", None), "frame_stats", None)
    return stats if isinstance(stats, FrameStats) else None


def _embedder(backend: Any) -> Callable[[Any], np.ndarray] | None:
    """windows `(M, K, *item)` from the token's buffer → embeddings `(M, P)`, when available."""
    encode = getattr(getattr(backend, "scorer", None), "encode_pixels", None)
    if encode is None:
        return None  # e.g. ONNX Runtime: the graph has no embedding output; pixel checks only
    return lambda windows: encode(windows).double().cpu().numpy()


class FrameCheck:
    """Checks a token's arriving frames against the scorer's `FrameStats` (see module docstring).

    Args:
        stats: the training frames' statistics.
        on_foreign: `ON_FOREIGN`.
        embed: windows → embeddings, or None to check pixels only.
        config: schedule and thresholds.
    """

    def __init__(
        self,
        stats: FrameStats,
        on_foreign: str = "warn",
        embed: Callable[[Any], np.ndarray] | None = None,
        config: FrameCheckConfig | None = None,
    ) -> None:
        self.stats = stats
        self.on_foreign = on_foreign
        self.embed = embed if stats.embeddings else None
        self.config = config or FrameCheckConfig()
        self.reported = False
        self.checks = 0  # checks run (for tests and benchmarks)
        self._arrivals = 0
        self._next = 0

    @classmethod
    def for_backend(
        cls, backend: Any, on_foreign: str, *, embeddings: bool = True
    ) -> FrameCheck | None:
        """The check for a token backend; None with ``on_foreign="ignore"`` or no recorded stats
        (an old checkpoint: nothing to compare against)."""
        if on_foreign not in ON_FOREIGN:
            raise ValueError(f"on_foreign must be one of {list(ON_FOREIGN)}, got {on_foreign!r}")
        stats = frame_stats_of(backend)
        if on_foreign == "ignore" or stats is None:
            return None
        return cls(stats, on_foreign, _embedder(backend) if embeddings else None)

    def restart(self) -> None:
        """A full token reset: check the next `first_frames` arrivals again."""
        self._arrivals = 0
        self._next = 0

    def due(self) -> bool:
        """Whether this frame arrival is checked (O(1); counts the arrival)."""
        arrival = self._arrivals
        self._arrivals += 1
        if self.reported and self.on_foreign == "warn":
            return False
        first = self.config.first_frames
        return arrival < first or (arrival - first) % self.config.every_frames == 0

    def observe(
        self,
        frames: np.ndarray,
        arriving: np.ndarray | None = None,
        windows: Callable[[int], Any] | None = None,
    ) -> None:
        """Check this arrival's frames (and, every so often, full windows); O(1) when not due.

        Args:
            frames: raw frames `(N, H, W, 3)` uint8.
            arriving: the streams whose frames arrive (None: all).
            windows: ``max_streams -> (m, K, *item)`` buffered windows of streams whose window is
                full (None or an empty result: none yet).
        """
        if not self.due():
            return
        self.checks += 1
        if arriving is not None:
            frames = frames[arriving]  # (M, H, W, 3)
        findings = self._pixel_findings(frames)
        if not findings and self._embedding_due(windows):
            # an embedding costs one backbone forward: once a window is full, then sparsely
            ready = windows(self.config.max_streams)
            if ready is not None and len(ready):
                self._next = self._arrivals + self.config.every_frames
                findings = self._embedding_findings(self.embed(ready))
        if findings:
            self._report(frames, findings)

    def _embedding_due(self, windows: Any) -> bool:
        if self.embed is None or windows is None:
            return False
        return self._arrivals >= self.config.first_frames and self._next <= self._arrivals

    def _pixel_findings(self, frames: np.ndarray) -> list[str]:
        """Findings against the best-matching family (none when any family matches)."""
        height, width = frames.shape[1:3]
        found = [self._family_findings(f, frames) for f in self.stats.families_for(height, width)]
        return min(found, key=len)

    def _family_findings(self, s: FrameStats, frames: np.ndarray) -> list[str]:
        cfg = self.config
        height, width = frames.shape[1:3]
        findings = []
        aspect, trained = width / height, s.frame_width / s.frame_height
        if (height, width) != (s.frame_height, s.frame_width):
            findings.append("size")
        if abs(aspect / trained - 1.0) > cfg.aspect_tolerance:
            findings.append(
                f"aspect {aspect:.2f} vs {trained:.2f} (non-square frames are letterboxed or "
                "folded into the square input)"
            )
        means, stds = frame_moments(frames)  # (M, 3)
        z_mean = np.abs(means - s.channel_mean) / np.maximum(s.frame_mean_std, SD_FLOOR)
        z_std = np.abs(stds - s.frame_std_mean) / np.maximum(s.frame_std_std, SD_FLOOR)
        if z_mean.max() > cfg.colour_z or z_std.max() > cfg.colour_z:
            findings.append(
                "colours differ: per-channel mean "
                f"{_levels(means.mean(0))} vs {_levels(s.channel_mean)}, std "
                f"{_levels(stds.mean(0))} vs {_levels(s.frame_std_mean)} (z up to "
                f"{max(z_mean.max(), z_std.max()):.1f}, limit {cfg.colour_z:g})"
            )
        return findings

    def _embedding_findings(self, embeddings: np.ndarray) -> list[str]:
        s = self.stats
        score = float(embedding_scores(s, embeddings).max())
        limit = self.config.embedding_ratio * s.embedding_score_max
        if score <= limit:
            return []
        return [
            f"the backbone embeds them far from its training windows (score {score:.2f}, "
            f"training at most {s.embedding_score_max:.2f}, limit {limit:.2f})"
        ]

    def _report(self, frames: np.ndarray, findings: list[str]) -> None:
        s = self.stats
        height, width = frames.shape[1:3]
        details = [f for f in findings if f != "size"]
        head = (
            f"frames are {height}×{width}, trained on {s.describe()}"
            if "size" in findings
            else f"frames look foreign to this scorer, trained on {s.describe()}"
        )
        message = (
            f"{head}{': ' if details else ''}{'; '.join(details)}; risk may be meaningless — "
            "see README 'Cameras' (RiskToken(..., on_foreign='ignore') silences this check, "
            "'error' makes it raise)"
        )
        if self.on_foreign == "error":
            raise ValueError(message)
        self.reported = True
        warnings.warn(message, ForeignFramesWarning, stacklevel=4)  # the caller of token.step


def _levels(values: Any) -> str:
    return "/".join(f"{v:.0f}" for v in values)
