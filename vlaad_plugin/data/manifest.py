"""The clip manifest: one JSON object per line (JSONL), frames stored beside it.

A manifest line describes one clip::

    {"clip_id": "highway-dense_s3_e0_c0_a1", "frames": "clips/highway-dense_s3_e0_c0_a1.avi",
     "label": "collision", "caption": "...", "split": "train", "collision_frame": 17, ...}

`frames` is a path relative to the manifest's folder (see `vlaad_plugin.data.video`).
`collision_frame` is the 0-based index, inside the clip, of the frame on which the collision is
first visible; `infraction["frame"]` is the same event as an index into the episode's 4 Hz frames.

`ManifestWriter` appends lines crash-safely: each line goes to disk whole in one `write` + `fsync`,
and opening with `resume=True` truncates a torn last line (a process killed mid-write) and knows the
clip ids already written, so a resumed collection adds no duplicates.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = [
    "LABELS",
    "SPLITS",
    "INFRACTION_TYPES",
    "ClipRecord",
    "read_manifest",
    "ManifestWriter",
    "SIM_SOURCE",
    "STOCK_ENV_SOURCE",
]

LABELS = ("collision", "normal")
SPLITS = ("train", "val", "test")
INFRACTION_TYPES = ("vehicle", "pedestrian", "layout", "offroad")
_REQUIRED_INFRACTION_KEYS = ("type", "frame", "message", "scenario")
SIM_SOURCE = "highway-env"
"""The ``source`` of `vlaad collect`'s single-agent clips of the project's worlds
(``-multiagent`` and a camera family, ``-stock``, are appended where they apply)."""
STOCK_ENV_SOURCE = "highway-env-stock-env"
"""The ``source`` of clips from highway-env's own registered envs (`vlaad collect-stock`)."""
_CLIP_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def _where(line: int | None) -> str:
    return f"manifest line {line}: " if line is not None else ""


def _check_type(
    name: str, value: Any, types: tuple[type, ...], line: int | None, *, optional: bool
):
    if value is None and optional:
        return
    # bool is an int subclass: a `true` in an integer field is a mistake, not a 1.
    ok = False if isinstance(value, bool) and bool not in types else isinstance(value, types)
    if not ok:
        want = " or ".join(t.__name__ for t in types) + (" or null" if optional else "")
        raise ValueError(
            f"{_where(line)}field {name!r}: expected {want}, got {type(value).__name__} {value!r}"
        )


@dataclass(frozen=True)
class ClipRecord:
    """One clip of the dataset (one manifest line).

    Attributes:
        clip_id: unique id, letters/digits/``_.-`` (used in file names).
        frames: path of the clip's frames, relative to the manifest's folder.
        label: ``"collision"`` or ``"normal"``.
        caption: the clip's text description (training-time only).
        split: ``"train"``, ``"val"`` or ``"test"``.
        collision_frame: 0-based frame index of the collision inside the clip (collision clips).
        num_frames: number of frames in the clip (40 for 10 s at 4 Hz).
        fps: frame rate of the stored frames (4.0 in highway-Collide).
        control_hz: control-tick rate of the agent that drove the episode.
        source: where the clip comes from (``"highway-env"``).
        agent: name of the driving agent (``"expert"``, ``"noisy-expert"``, ...).
        scenario: scenario configuration name (the unit of the train/val split).
        seed: episode seed.
        augmented: True for the x5 re-cuts of a collision (collision placed in [0.1, 0.9]).
        parent_id: id of the event the clip was cut from (shared by all cuts of one collision).
        infraction: the infraction log entry (at least type, frame, message, scenario).
        meta: free-form JSON-serialisable extras (episode tick of the first frame, ...).
    """

    clip_id: str
    frames: str
    label: str
    caption: str
    split: str
    collision_frame: int | None = None
    num_frames: int | None = None
    fps: float | None = None
    control_hz: float | None = None
    source: str | None = None
    agent: str | None = None
    scenario: str | None = None
    seed: int | None = None
    augmented: bool = False
    parent_id: str | None = None
    infraction: dict | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._validate(None)

    def _validate(self, line: int | None) -> None:
        w = _where(line)
        _check_type("clip_id", self.clip_id, (str,), line, optional=False)
        if not _CLIP_ID_RE.match(self.clip_id):
            raise ValueError(
                f"{w}field 'clip_id': expected letters, digits and '_.-' (starting with a letter "
                f"or digit), got {self.clip_id!r}"
            )
        _check_type("frames", self.frames, (str,), line, optional=False)
        if not self.frames or os.path.isabs(self.frames) or ".." in Path(self.frames).parts:
            raise ValueError(
                f"{w}field 'frames': expected a path relative to the manifest's folder (no '..'), "
                f"got {self.frames!r}"
            )
        _check_type("label", self.label, (str,), line, optional=False)
        if self.label not in LABELS:
            raise ValueError(f"{w}field 'label': expected one of {LABELS}, got {self.label!r}")
        _check_type("caption", self.caption, (str,), line, optional=False)
        if not self.caption.strip():
            raise ValueError(
                f"{w}field 'caption': expected a non-empty string, got {self.caption!r}"
            )
        _check_type("split", self.split, (str,), line, optional=False)
        if self.split not in SPLITS:
            raise ValueError(f"{w}field 'split': expected one of {SPLITS}, got {self.split!r}")
        for name in ("collision_frame", "num_frames", "seed"):
            _check_type(name, getattr(self, name), (int,), line, optional=True)
        for name in ("fps", "control_hz"):
            value = getattr(self, name)
            _check_type(name, value, (int, float), line, optional=True)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{w}field {name!r}: expected a finite number > 0, got {value!r}")
        for name in ("source", "agent", "scenario", "parent_id"):
            _check_type(name, getattr(self, name), (str,), line, optional=True)
        _check_type("augmented", self.augmented, (bool,), line, optional=False)
        _check_type("infraction", self.infraction, (dict,), line, optional=True)
        _check_type("meta", self.meta, (dict,), line, optional=False)
        if self.num_frames is not None and self.num_frames < 1:
            raise ValueError(f"{w}field 'num_frames': expected >= 1, got {self.num_frames}")
        if self.label == "normal":
            if self.collision_frame is not None:
                raise ValueError(
                    f"{w}field 'collision_frame': expected null for a 'normal' clip, "
                    f"got {self.collision_frame} (label and collision_frame disagree)"
                )
            if self.infraction is not None:
                raise ValueError(f"{w}field 'infraction': expected null for a 'normal' clip")
        if self.collision_frame is not None:
            hi = self.num_frames - 1 if self.num_frames is not None else None
            if self.collision_frame < 0 or (hi is not None and self.collision_frame > hi):
                rng = f"[0, {hi}]" if hi is not None else ">= 0"
                raise ValueError(
                    f"{w}field 'collision_frame': expected {rng}, got {self.collision_frame}"
                )
        if self.infraction is not None:
            missing = [k for k in _REQUIRED_INFRACTION_KEYS if k not in self.infraction]
            if missing:
                raise ValueError(
                    f"{w}field 'infraction': missing keys {missing} "
                    f"(required: {list(_REQUIRED_INFRACTION_KEYS)})"
                )
            if self.infraction["type"] not in INFRACTION_TYPES:
                raise ValueError(
                    f"{w}field 'infraction.type': expected one of {INFRACTION_TYPES}, "
                    f"got {self.infraction['type']!r}"
                )

    def to_json(self) -> dict:
        """The manifest line as a JSON-serialisable dict (every field, None as null)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["infraction"] = None if self.infraction is None else dict(self.infraction)
        out["meta"] = dict(self.meta)
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any], *, line: int | None = None) -> ClipRecord:
        """Build a record from a parsed manifest line; unknown, missing or bad fields raise.

        Args:
            d: the parsed JSON object.
            line: 1-based manifest line number, named in error messages.
        """
        w = _where(line)
        if not isinstance(d, Mapping):
            raise ValueError(f"{w}expected a JSON object, got {type(d).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"{w}unknown field(s) {unknown}; valid fields: {names}")
        required = names[:5]  # clip_id, frames, label, caption, split
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"{w}missing required field(s) {missing}")
        kwargs = dict(d)
        if kwargs.get("meta") is None:
            kwargs["meta"] = {}
        if kwargs.get("augmented") is None:
            kwargs["augmented"] = False
        try:
            return cls(**kwargs)
        except ValueError as exc:
            raise ValueError(f"{w}{exc}") from None


def _parse_line(text: str, line: int) -> ClipRecord:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"manifest line {line}: invalid JSON ({exc.msg} at column {exc.colno})"
        ) from None
    return ClipRecord.from_json(obj, line=line)


def read_manifest(path: str | os.PathLike, *, skip_bad: bool = False) -> list[ClipRecord]:
    """Read a JSONL manifest.

    Args:
        path: the manifest file.
        skip_bad: skip (with a warning) lines that fail to parse instead of raising.

    Returns:
        The records in file order. Blank lines are ignored; duplicate clip ids raise.

    Raises:
        ValueError: a bad line (message names the path and line number), or a duplicate id.
        FileNotFoundError: no such manifest.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"manifest not found: expected a JSONL file at {str(path)!r}")
    records: list[ClipRecord] = []
    seen: dict[str, int] = {}
    with open(path, encoding="utf-8") as fh:
        for line_no, text in enumerate(fh, start=1):
            if not text.strip():
                continue
            try:
                rec = _parse_line(text, line_no)
                if rec.clip_id in seen:
                    raise ValueError(
                        f"manifest line {line_no}: duplicate clip_id {rec.clip_id!r} "
                        f"(first on line {seen[rec.clip_id]})"
                    )
            except ValueError as exc:
                if skip_bad:
                    warnings.warn(f"{path}: skipping {exc}", stacklevel=2)
                    continue
                raise ValueError(f"{path}: {exc}") from None
            seen[rec.clip_id] = line_no
            records.append(rec)
    return records


class ManifestWriter:
    """Append-only, crash-safe JSONL manifest writer.

    Each `append` writes the whole line with one ``os.write`` on an ``O_APPEND`` descriptor, then
    fsyncs, so a ``kill -9`` leaves at most one torn last line; `ManifestWriter(path, resume=True)`
    truncates such a line and loads the ids already present.

    Args:
        path: the manifest file (its folder is created).
        resume: continue an existing manifest. Without it an existing non-empty manifest is an
            error (refusing to silently mix two collections).
        fsync: fsync after every line (on by default; off only for throwaway data).
    """

    def __init__(self, path: str | os.PathLike, *, resume: bool, fsync: bool = True) -> None:
        self.path = Path(path)
        self._fsync = bool(fsync)
        self._ids: set[str] = set()
        self.truncated_bytes = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists and not resume:
            raise FileExistsError(
                f"manifest {str(self.path)!r} already has entries: pass resume=True "
                "(`vlaad collect --resume`) to continue it, or choose an empty output folder"
            )
        if exists:
            self.truncated_bytes = self._repair_tail()
            for rec in read_manifest(self.path):
                self._ids.add(rec.clip_id)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def _repair_tail(self) -> int:
        """Truncate an incomplete last line (no trailing newline); return the bytes removed."""
        with open(self.path, "rb+") as fh:
            data = fh.read()
            if not data or data.endswith(b"\n"):
                return 0
            keep = data.rfind(b"\n") + 1  # 0 when the only line is torn
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())
            return len(data) - keep

    def __contains__(self, clip_id: object) -> bool:
        return clip_id in self._ids

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def clip_ids(self) -> frozenset[str]:
        """The ids written so far (including those found on resume)."""
        return frozenset(self._ids)

    def append(self, record: ClipRecord) -> None:
        """Append one record as one whole line; a duplicate clip id raises ValueError."""
        if not isinstance(record, ClipRecord):
            raise TypeError(f"expected a ClipRecord, got {type(record).__name__}")
        if self._fd is None:
            raise ValueError(f"manifest writer for {str(self.path)!r} is closed")
        if record.clip_id in self._ids:
            raise ValueError(
                f"duplicate clip_id {record.clip_id!r}: already in {str(self.path)!r} "
                "(check `in writer` before appending when resuming)"
            )
        data = (json.dumps(record.to_json(), ensure_ascii=False, sort_keys=True) + "\n").encode()
        view = memoryview(data)
        while view:  # os.write may write less than asked on some filesystems
            n = os.write(self._fd, view)
            view = view[n:]
        if self._fsync:
            os.fsync(self._fd)
        self._ids.add(record.clip_id)

    def extend(self, records: Iterable[ClipRecord]) -> None:
        """Append several records in order."""
        for rec in records:
            self.append(rec)

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> ManifestWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()
