"""`pipeline.stages.split_counts`: the collision events an open-loop AUC rests on."""

from __future__ import annotations

from vlaad_plugin.data.manifest import ClipRecord
from vlaad_plugin.pipeline.stages import split_counts


def clip(clip_id: str, label: str, split: str, parent: str | None) -> ClipRecord:
    extra = {"collision_frame": 3} if label == "collision" else {}
    return ClipRecord(
        clip_id, f"clips/{clip_id}.npz", label, "a caption", split, parent_id=parent, **extra
    )


def test_re_cuts_of_one_collision_count_as_one_event():
    records = [
        clip("e1-c0", "collision", "val", "e1-c0"),
        *(clip(f"e1-c0a{k}", "collision", "val", "e1-c0") for k in range(1, 6)),
        clip("e2-c0", "collision", "val", "e2-c0"),
        clip("e3-c0", "collision", "train", "e3-c0"),
        clip("e1-n0", "normal", "val", "e1-n"),
    ]
    assert split_counts(records, "val") == {"clips": 8, "collision_clips": 7, "collision_events": 2}
    assert split_counts(records, "test") == {
        "clips": 0,
        "collision_clips": 0,
        "collision_events": 0,
    }
