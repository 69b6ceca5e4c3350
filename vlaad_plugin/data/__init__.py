"""Clip datasets on disk: the JSONL manifest and the clips' frames.

```python
from vlaad_plugin.data import ClipRecord, ManifestWriter, read_manifest, load_clip
records = read_manifest("runs/quick/manifest.jsonl")
frames = load_clip(records[0], "runs/quick")          # (L, H, W, 3) uint8 RGB
```
"""

from vlaad_plugin.data.manifest import (
    INFRACTION_TYPES,
    LABELS,
    SPLITS,
    ClipRecord,
    ManifestWriter,
    read_manifest,
)
from vlaad_plugin.data.video import (
    DEFAULT_FRAME_SUFFIX,
    FRAME_FORMATS,
    load_clip,
    read_frames,
    write_frames,
)

__all__ = [
    "INFRACTION_TYPES",
    "LABELS",
    "SPLITS",
    "ClipRecord",
    "ManifestWriter",
    "read_manifest",
    "DEFAULT_FRAME_SUFFIX",
    "FRAME_FORMATS",
    "load_clip",
    "read_frames",
    "write_frames",
]
