"""Manifest records, the crash-safe writer, and lossless clip frames on disk."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.data import (
    ClipRecord,
    ManifestWriter,
    load_clip,
    read_frames,
    read_manifest,
    write_frames,
)


def _rec(i: int = 0, **kw) -> ClipRecord:
    base = dict(
        clip_id=f"c{i}",
        frames=f"clips/c{i}.avi",
        label="collision",
        caption="the ego car drives into the back of a slower car",
        split="train",
        collision_frame=12,
        num_frames=40,
        fps=4.0,
        control_hz=20.0,
        scenario="highway-dense",
        seed=3,
        infraction={"type": "vehicle", "frame": 30, "message": "m", "scenario": "highway-dense"},
    )
    base.update(kw)
    return ClipRecord(**base)


def test_roundtrip_json():
    rec = _rec(meta={"start_frame": 18})
    again = ClipRecord.from_json(json.loads(json.dumps(rec.to_json())))
    assert again == rec


@settings(max_examples=25, deadline=None)
@given(
    cf=st.one_of(st.none(), st.integers(0, 39)),
    seed=st.one_of(st.none(), st.integers(0, 2**31)),
    caption=st.text(min_size=1, max_size=40).filter(lambda s: s.strip()),
)
def test_roundtrip_property(cf, seed, caption):
    rec = _rec(collision_frame=cf, seed=seed, caption=caption)
    assert ClipRecord.from_json(json.loads(json.dumps(rec.to_json()))) == rec


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"label": "crash"}, "field 'label'"),
        ({"split": "training"}, "field 'split'"),
        ({"collision_frame": 40}, "field 'collision_frame'"),
        ({"collision_frame": True}, "field 'collision_frame'"),
        ({"seed": "3"}, "field 'seed'"),
        ({"frames": "/abs/c.avi"}, "field 'frames'"),
        ({"frames": "../c.avi"}, "field 'frames'"),
        ({"clip_id": "a b"}, "field 'clip_id'"),
        ({"fps": 0}, "field 'fps'"),
        ({"infraction": {"type": "vehicle"}}, "field 'infraction'"),
        (
            {"infraction": {"type": "tree", "frame": 1, "message": "", "scenario": "x"}},
            "infraction.type",
        ),
        ({"bogus": 1}, "unknown field"),
    ],
)
def test_bad_fields_name_line_and_field(change, needle):
    d = _rec().to_json()
    d.update(change)
    with pytest.raises(ValueError, match="manifest line 7") as err:
        ClipRecord.from_json(d, line=7)
    assert needle in str(err.value)


def test_missing_required_field():
    d = _rec().to_json()
    del d["caption"]
    with pytest.raises(
        ValueError, match=r"manifest line 2: missing required field\(s\) \['caption'\]"
    ):
        ClipRecord.from_json(d, line=2)


def test_normal_clip_cannot_carry_collision_frame():
    with pytest.raises(ValueError, match="label and collision_frame disagree"):
        _rec(label="normal", infraction=None)


def test_read_manifest_names_line(tmp_path):
    p = tmp_path / "manifest.jsonl"
    good = json.dumps(_rec(0).to_json())
    bad = good.replace('"collision"', '"crash"', 1)
    p.write_text(good + "\n\n" + bad + "\n")
    with pytest.raises(ValueError, match="manifest line 3: field 'label'"):
        read_manifest(p)
    with pytest.warns(UserWarning, match="skipping"):
        recs = read_manifest(p, skip_bad=True)
    assert [r.clip_id for r in recs] == ["c0"]


def test_read_manifest_duplicate_ids(tmp_path):
    p = tmp_path / "m.jsonl"
    line = json.dumps(_rec(0).to_json())
    p.write_text(line + "\n" + line + "\n")
    with pytest.raises(ValueError, match="line 2: duplicate clip_id 'c0' \\(first on line 1\\)"):
        read_manifest(p)


def test_writer_resume_truncates_torn_line(tmp_path):
    p = tmp_path / "m.jsonl"
    with ManifestWriter(p, resume=False) as w:
        w.append(_rec(0))
        w.append(_rec(1))
        assert "c1" in w and "c2" not in w
        with pytest.raises(ValueError, match="duplicate clip_id 'c1'"):
            w.append(_rec(1))
    torn = json.dumps(_rec(2).to_json())[:37]
    with open(p, "a") as fh:
        fh.write(torn)  # a writer killed mid-line
    with pytest.raises(FileExistsError, match="resume=True"):
        ManifestWriter(p, resume=False)
    with ManifestWriter(p, resume=True) as w:
        assert w.truncated_bytes == len(torn)
        assert w.clip_ids == {"c0", "c1"}
        w.append(_rec(2))
    assert [r.clip_id for r in read_manifest(p)] == ["c0", "c1", "c2"]
    assert p.read_bytes().endswith(b"\n")


def test_writer_resume_on_single_torn_line(tmp_path):
    p = tmp_path / "m.jsonl"
    p.write_text('{"clip_id": "c0", "fra')
    with ManifestWriter(p, resume=True) as w:
        assert len(w) == 0
    assert p.read_bytes() == b""


@pytest.mark.parametrize("suffix", [".avi", ".mkv", ""])
def test_frames_lossless_roundtrip(tmp_path, suffix):
    frames = np.random.default_rng(0).integers(0, 256, (5, 24, 32, 3), dtype=np.uint8)
    path = tmp_path / f"clip{suffix}"
    write_frames(frames, path)
    write_frames(frames[::-1].copy(), path)  # overwrite in place
    out = read_frames(path)
    assert out.dtype == np.uint8 and out.shape == frames.shape
    np.testing.assert_array_equal(out, frames[::-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"clip{suffix}"]  # no temp left


def test_frames_input_checks(tmp_path):
    with pytest.raises(ValueError, match="expected dtype uint8, got float32 - already normalised"):
        write_frames(np.zeros((2, 8, 8, 3), np.float32), tmp_path / "a.avi")
    with pytest.raises(ValueError, match=r"expected shape \(L, H, W, 3\), got \(8, 8, 3\)"):
        write_frames(np.zeros((8, 8, 3), np.uint8), tmp_path / "a.avi")
    with pytest.raises(ValueError, match="is lossy"):
        write_frames(np.zeros((2, 8, 8, 3), np.uint8), tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="got suffix '.gif'"):
        write_frames(np.zeros((2, 8, 8, 3), np.uint8), tmp_path / "a.gif")


def test_read_missing_and_corrupt(tmp_path):
    with pytest.raises(ValueError, match="frames not found: .*nope.avi"):
        read_frames(tmp_path / "nope.avi")
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(ValueError, match="bad.avi"):
        read_frames(bad)


def test_load_clip_names_clip(tmp_path):
    frames = np.full((40, 16, 16, 3), 7, np.uint8)
    write_frames(frames, tmp_path / "clips" / "c0.avi")
    np.testing.assert_array_equal(load_clip(_rec(0), tmp_path), frames)
    with pytest.raises(ValueError, match="clip 'c1'.*frames not found"):
        load_clip(_rec(1), tmp_path)
    write_frames(frames[:10].copy(), tmp_path / "clips" / "c2.avi")
    with pytest.raises(ValueError, match="clip 'c2'.*expected 40 frames"):
        load_clip(_rec(2), tmp_path)
