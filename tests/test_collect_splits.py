"""Tests for the test split and the failing agent's normal clips of `vlaad collect`."""

from __future__ import annotations

import pytest
from test_collect import TINY as COLLECT_TINY

from vlaad_plugin.collect import CollectConfig, collect_shard, make_shards
from vlaad_plugin.collect.config import PRESETS

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

# test_collect's tiny collection, with one validation normal episode and one augmentation.
TINY = {**COLLECT_TINY, "val_normal_episodes": 1, "augment": 1}


def test_a_test_split_with_seeds_of_its_own():
    base = make_shards(CollectConfig(**TINY))
    cfg = CollectConfig(**TINY, test_variants=(3,), test_failure_episodes=2, test_normal_episodes=1)
    shards = make_shards(cfg)
    assert shards[: len(base)] == base  # the other splits are untouched
    test = [s for s in shards if s.split == "test"]
    assert [(s.variant, s.role) for s in test] == [(3, "failure")] * 2 + [(3, "normal")]
    others = {s.seed for s in shards if s.split != "test"}
    assert not others & {s.seed for s in test}
    assert {s.shard_id for s in test}.isdisjoint({s.shard_id for s in base})


def test_test_variants_never_overlap_training():
    with pytest.raises(ValueError, match="test_variants"):
        CollectConfig(**TINY, test_variants=(0,))
    with pytest.raises(ValueError, match="test_failure_episodes"):
        CollectConfig(**TINY, test_failure_episodes=-1)


def test_presets_keep_their_collections_and_medium_has_a_test_split():
    for name in ("smoke", "quick", "full"):
        cfg = PRESETS[name]
        assert cfg.test_variants == () and cfg.failing_normal_clips == 0
        assert not [s for s in make_shards(cfg) if s.split == "test"]
    medium = PRESETS["medium"]
    assert medium.test_variants == (3,) and medium.failing_normal_clips > 0
    shards = make_shards(medium)
    assert {s.split for s in shards} == {"train", "val", "test"}
    assert len(shards) > len(make_shards(PRESETS["quick"]))


def test_failing_agent_gives_normal_clips_of_its_collision_free_stretch(tmp_path):
    cfg = CollectConfig(**TINY, failing_normal_clips=2)
    plain = CollectConfig(**TINY)
    shard = next(s for s in make_shards(cfg) if s.role == "failure")
    recs = collect_shard(cfg, shard, tmp_path / "a")
    normal = [r for r in recs if r.label == "normal"]
    assert normal and all(r.agent == "degraded" for r in normal)
    col = [r for r in recs if r.label == "collision"]
    for r in normal:
        assert r.parent_id.endswith("-n")
        if col:  # normal windows end at least 2 s before the collision
            crash = col[0].infraction["frame"]
            assert r.meta["episode_start_frame"] + r.num_frames <= crash - 2 * 4
    # the same shard without the flag writes exactly the collision clips, unchanged
    again = collect_shard(plain, shard, tmp_path / "b")
    assert [r.to_json() for r in again] == [r.to_json() for r in col]


def test_large_is_medium_with_twice_the_events_and_the_oracle_recorded():
    large, medium = PRESETS["large"], PRESETS["medium"]
    same = medium.replace(failure_episodes=7, val_failure_episodes=3, test_failure_episodes=4)
    assert make_shards(large) == make_shards(same)  # the same episodes as `--preset medium --set`
    assert large.record_oracle and not medium.record_oracle
