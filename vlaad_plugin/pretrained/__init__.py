"""Scorers that ship with the package, loadable offline by name: ``highway-embedded`` (the
default; the project's own render), ``highway-cameras`` (that render and highway-env's stock
viewer) and ``highway-stock`` (highway-env's own envs as a plain ``gym.make(...,
render_mode="rgb_array")`` agent sees them: new heads on ``highway-cameras``' frozen backbone).

Each shipped scorer is a directory of package data under ``vlaad_plugin/pretrained/<name>/``:
the scorer itself (``config.json`` + ``model.safetensors``, as `VLAADScorer.save_pretrained`
writes it), ``heads/`` (the other heads trained on the same frozen backbone, in `vlaad train`'s
run layout, so `vlaad_plugin.training.export_variant` can write any of them as a scorer), the
training run's ``table.md`` / ``streaming.md`` / ``metrics.json`` and its data card ``CARD.md``.

Every place that takes a scorer directory also takes a shipped name (`resolve`):
``VLAADScorer.from_pretrained("highway-embedded")``, ``RiskToken.from_pretrained(...)``,
``vlaad evaluate --run highway-embedded``, ``vlaad export highway-embedded out.onnx`` and
``vlaad demo --scorers shipped``. An existing directory always wins over a shipped name, so a
path that loaded before loads the same now.

`python -m vlaad_plugin.pretrained.build` retrains and repackages a shipped scorer.
"""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT", "names", "resolve", "shipped_name", "shipped_info", "SHIPPED_KEY"]

DEFAULT = "highway-embedded"
"""The shipped scorer the documentation loads (the embedded backbone, highway-Collide)."""

SHIPPED_KEY = "shipped"
"""The provenance key of a shipped scorer: ``{"name", "version", ...}`` (see `shipped_info`)."""


def _root() -> Path:
    """The installed folder of this package (a real folder: wheels install unpacked)."""
    return Path(str(resources.files(__name__)))


def names() -> tuple[str, ...]:
    """The names of the shipped scorers, sorted (each a folder holding a ``config.json``)."""
    root = _root()
    return tuple(sorted(p.name for p in root.iterdir() if (p / "config.json").is_file()))


def shipped_name(name_or_path: str | os.PathLike) -> str | None:
    """The shipped name ``name_or_path`` stands for, or None (an existing directory, which
    wins over a shipped name, or anything else)."""
    if Path(name_or_path).is_dir():
        return None
    text = os.fspath(name_or_path)
    return text if text in names() else None


def resolve(name_or_path: str | os.PathLike) -> Path:
    """A scorer directory from a shipped name or a directory.

    Args:
        name_or_path: an existing directory (returned as is) or the name of a shipped scorer
            (`names()`: its installed directory).

    Raises:
        ValueError: neither a directory nor a shipped name; the message lists the names.
    """
    path = Path(name_or_path)
    if os.fspath(name_or_path) and path.is_dir():  # (Path("") is the working directory)
        return path
    name = shipped_name(name_or_path)
    if name is not None:
        return _root() / name
    raise ValueError(
        f"{os.fspath(name_or_path)!r}: expected a scorer directory (config.json + "
        f"model.safetensors, or a `vlaad train` run directory) or the name of a shipped scorer "
        f"{list(names())}; no such directory"
    )


def shipped_info(name: str) -> dict[str, Any]:
    """What a shipped scorer records about itself: its ``provenance["shipped"]`` entry
    (name, version, the vlaad-plugin version that built it, the command that reproduces it)."""
    if name not in names():
        raise ValueError(f"{name!r} is not a shipped scorer; shipped: {list(names())}")
    document = json.loads((_root() / name / "config.json").read_text())
    info = dict((document.get("provenance") or {}).get(SHIPPED_KEY) or {})
    info.setdefault("name", name)
    return info
