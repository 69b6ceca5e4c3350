"""Clip frames on disk: lossless, atomic, one file per clip by default.

Formats (chosen by the path):

- ``*.avi`` (default for collection): PNG-in-AVI ("MPNG" codec) through OpenCV's FFmpeg backend.
  Lossless (frames read back bit-identical), one file per clip, the smallest of the lossless
  options measured (40 frames of 128x128: 28 KB vs 32 KB as a PNG folder, 41 KB FFV1-in-MKV).
  One file per clip keeps a paper-scale dataset (tens of thousands of clips) at tens of
  thousands of files instead of millions.
- ``*.mkv``: FFV1, lossless.
- a folder (path without a suffix): ``000000.png``, ``000001.png``, ... (lossless, easiest to
  inspect by eye).
- ``*.mp4``: mp4v, **lossy** (pixel errors up to ~150 / 255 were measured): frames then differ
  from what the scorer sees at run time; accepted only with ``lossy_ok=True``.

Writes go to a temporary name in the same folder and are moved into place with `os.replace`, so a
killed process never leaves a half-written clip under the final name.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["FRAME_FORMATS", "DEFAULT_FRAME_SUFFIX", "write_frames", "read_frames", "load_clip"]

DEFAULT_FRAME_SUFFIX = ".avi"
# suffix -> (OpenCV fourcc, lossless)
_VIDEO_CODECS = {".avi": ("MPNG", True), ".mkv": ("FFV1", True), ".mp4": ("mp4v", False)}
FRAME_FORMATS = ("dir", *_VIDEO_CODECS)


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading/writing clip frames needs OpenCV: pip install 'vlaad-plugin[highway]' "
            "(opencv-python-headless)"
        ) from exc
    return cv2


def _check_frames(frames: np.ndarray) -> np.ndarray:
    if not isinstance(frames, np.ndarray):
        raise TypeError(
            f"frames: expected a numpy array (L, H, W, 3) uint8, got {type(frames).__name__}"
        )
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(
            f"frames: expected shape (L, H, W, 3), got {frames.shape} "
            "(a single frame? add a leading axis with frames[None])"
        )
    if frames.dtype != np.uint8:
        hint = (
            " - already normalised to [0, 1]?" if np.issubdtype(frames.dtype, np.floating) else ""
        )
        raise ValueError(f"frames: expected dtype uint8, got {frames.dtype}{hint}")
    if frames.shape[0] < 1 or frames.shape[1] < 1 or frames.shape[2] < 1:
        raise ValueError(f"frames: expected at least one non-empty frame, got shape {frames.shape}")
    return np.ascontiguousarray(frames)


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_frames(
    frames: np.ndarray,
    path: str | os.PathLike,
    *,
    fps: float = 4.0,
    lossy_ok: bool = False,
    fsync: bool = True,
) -> None:
    """Write an RGB clip atomically.

    Args:
        frames: (L, H, W, 3) uint8 RGB.
        path: destination; its suffix picks the format (see the module docstring).
        fps: frame rate recorded in video containers.
        lossy_ok: allow the lossy ``.mp4`` format.
        fsync: fsync the file before moving it into place.

    Raises:
        ValueError: bad frames, unknown suffix, lossy format without ``lossy_ok``, or the encoder
            failed to open (OpenCV built without FFmpeg).
    """
    frames = _check_frames(frames)
    cv2 = _cv2()
    path = Path(path)
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = frames[..., ::-1]  # OpenCV is BGR  # (L, H, W, 3)
    if suffix == "":
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
        try:
            for i, frame in enumerate(bgr):
                if not cv2.imwrite(str(tmp / f"{i:06d}.png"), np.ascontiguousarray(frame)):
                    raise ValueError(f"could not write PNG frame {i} under {str(tmp)!r}")
            if fsync:
                for child in tmp.iterdir():
                    _fsync_path(child)
            if path.exists():  # replace an older copy: move it aside, then swap
                old = path.with_name(f".{path.name}.old-{os.getpid()}")
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return
    if suffix not in _VIDEO_CODECS:
        raise ValueError(
            f"frames path {str(path)!r}: expected a folder (no suffix) or one of "
            f"{sorted(_VIDEO_CODECS)}, got suffix {suffix!r}"
        )
    fourcc, lossless = _VIDEO_CODECS[suffix]
    if not lossless and not lossy_ok:
        raise ValueError(
            f"frames path {str(path)!r}: {suffix} is lossy (frames would differ from what the "
            "scorer sees at run time); use .avi (lossless, default) or pass lossy_ok=True"
        )
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        h, w = frames.shape[1:3]
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
        if not writer.isOpened():
            raise ValueError(
                f"OpenCV could not open a {fourcc} encoder for {str(path)!r} "
                "(OpenCV built without FFmpeg?); use a PNG folder (path without suffix)"
            )
        try:
            for frame in bgr:
                writer.write(np.ascontiguousarray(frame))
        finally:
            writer.release()
        if fsync:
            _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_frames(path: str | os.PathLike) -> np.ndarray:
    """Read a clip written by `write_frames` (or any video OpenCV decodes).

    Returns:
        (L, H, W, 3) uint8 RGB.

    Raises:
        ValueError: missing, empty or undecodable path (the message names it).
    """
    cv2 = _cv2()
    path = Path(path)
    if not path.exists():
        raise ValueError(f"frames not found: {str(path)!r}")
    out: list[np.ndarray] = []
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".png")
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"corrupt frame {str(p)!r} (OpenCV could not decode it)")
            out.append(img[..., ::-1])
    else:
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                raise ValueError(
                    f"corrupt or unsupported video {str(path)!r} (OpenCV could not open it)"
                )
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                out.append(img[..., ::-1])
        finally:
            cap.release()
    if not out:
        raise ValueError(f"no frames could be decoded from {str(path)!r} (empty or corrupt)")
    shapes = {f.shape for f in out}
    if len(shapes) != 1:
        raise ValueError(f"frames of {str(path)!r} differ in size: {sorted(shapes)}")
    return np.ascontiguousarray(np.stack(out))  # (L, H, W, 3)


def load_clip(record, manifest_dir: str | os.PathLike) -> np.ndarray:
    """Load the frames of a `ClipRecord`, resolved against the manifest's folder.

    Returns:
        (L, H, W, 3) uint8 RGB.

    Raises:
        ValueError: unreadable frames or a frame count that disagrees with ``record.num_frames``
            (the message names the clip id and the path).
    """
    path = Path(manifest_dir) / record.frames
    try:
        frames = read_frames(path)
    except ValueError as exc:
        raise ValueError(f"clip {record.clip_id!r} ({str(path)!r}): {exc}") from None
    if record.num_frames is not None and frames.shape[0] != record.num_frames:
        raise ValueError(
            f"clip {record.clip_id!r} ({str(path)!r}): expected {record.num_frames} frames "
            f"(manifest num_frames), got {frames.shape[0]} - truncated file?"
        )
    return frames
