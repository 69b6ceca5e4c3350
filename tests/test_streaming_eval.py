"""Tests for vlaad_plugin.training.streaming_eval and vlaad_plugin.training.balance."""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import pytest
import torch

from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data.manifest import ClipRecord
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import balance as B
from vlaad_plugin.training import cli
from vlaad_plugin.training import streaming_eval as SE
from vlaad_plugin.training.cache import load_manifest
from vlaad_plugin.training.episodes import Episode, EpisodeEmbeddings
from vlaad_plugin.training.heads import HeadResult, make_head
from vlaad_plugin.training.synthetic import write_synthetic_manifest


def _rec(i, label, agent, split="train"):
    return ClipRecord(
        clip_id=f"c{i}",
        frames=f"clips/c{i}.avi",
        label=label,
        caption=f"caption {label}",
        split=split,
        collision_frame=10 if label == "collision" else None,
        num_frames=20,
        fps=4.0,
        agent=agent,
    )


def test_confound_and_balance():
    recs = [_rec(i, "collision", "degraded") for i in range(4)]
    recs += [_rec(10 + i, "normal", "expert") for i in range(6)]
    recs += [_rec(20 + i, "normal", "degraded") for i in range(3)]
    idx = np.arange(len(recs))
    before = B.agent_confound(recs, idx)
    assert before["counts"]["expert"] == {"collision": 0, "normal": 6}
    assert before["agent_auc"] > 0.8  # who drove nearly gives the label away
    kept = B.balance_by_agent(recs, idx, seed=0)
    after = B.agent_confound(recs, kept)
    assert after["counts"] == {"degraded": {"collision": 4, "normal": 3}}
    assert math.isnan(after["agent_auc"]) or after["agent_auc"] == pytest.approx(0.5)
    assert np.array_equal(kept, B.balance_by_agent(recs, idx, seed=0))


def test_balance_keeps_the_collision_mix_of_two_agents():
    recs = [_rec(i, "collision", "degraded") for i in range(3)]
    recs += [_rec(5, "collision", "expert")]
    recs += [_rec(10 + i, "normal", "expert") for i in range(8)]
    recs += [_rec(20 + i, "normal", "degraded") for i in range(6)]
    kept = B.balance_by_agent(recs, np.arange(len(recs)), seed=1)
    c = B.agent_confound(recs, kept)
    # collision shares 3/4 degraded, 1/4 expert; degraded has 6 normals -> 8 normal in all
    assert c["counts"]["degraded"]["normal"] == 6 and c["counts"]["expert"]["normal"] == 2
    assert c["agent_auc"] == pytest.approx(0.5)


def test_keep_collision_types_drops_only_the_other_collisions():
    kinds = ("vehicle", "offroad", "pedestrian", "offroad", None)
    recs = [
        dataclasses.replace(
            _rec(i, "collision", "policy"),
            infraction=None
            if k is None
            else {"type": k, "frame": 10, "message": "m", "scenario": "s"},
        )
        for i, k in enumerate(kinds)
    ]
    recs += [_rec(10 + i, "normal", "policy") for i in range(3)]
    idx = np.arange(len(recs))
    kept = B.keep_collision_types(recs, idx, ("vehicle", "pedestrian"))
    assert kept.tolist() == [0, 2, 5, 6, 7]  # no departure, no collision of unknown kind
    assert B.keep_collision_types(recs, idx[5:], ("vehicle",)).tolist() == [5, 6, 7]
    assert B.keep_collision_types(recs, idx[:0], ("vehicle",)).size == 0
    for bad in ((), ("vehicle", "curb")):
        with pytest.raises(ValueError, match="non-empty subset"):
            B.keep_collision_types(recs, idx, bad)
    parser = argparse.ArgumentParser()
    cli.add_train_arguments(parser)
    args = parser.parse_args(
        ["--manifest", "m", "--out", "o", "--collision-types", "vehicle, layout"]
    )
    assert args.collision_types == "vehicle, layout"


def _episode(name, split, collision, length=24, scenario="highway"):
    return Episode(name, split, scenario, "degraded" if collision else "expert", 4.0, 0,
                   length, collision, ())  # fmt: skip


@pytest.fixture(scope="module")
def setup():
    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0).eval()
    eps = [
        _episode("v-col", "val", 16),
        _episode("v-nor", "val", None),
        _episode("t-col", "test", 18),
        _episode("t-col2", "test", 12, scenario="merge"),
        _episode("t-nor", "test", None, length=240),
    ]
    rng = torch.Generator().manual_seed(0)
    p = scorer.config.video_dim
    lengths = [e.length for e in eps]
    emb = EpisodeEmbeddings(
        eps, torch.randn(sum(lengths), p, generator=rng), torch.tensor(np.r_[0, np.cumsum(lengths)])
    )
    results = []
    for seed in (0, 1):
        head = make_head(scorer, True, seed)
        state = {
            k: v for k, v in head.state_dict().items() if k.startswith(("adapter", "detector"))
        }
        results.append(HeadResult("full", seed, True, True, 0.5, state))
    results.append(HeadResult("zero_shot", 0, False, False, 0.1, {}))
    return scorer, emb, results


def test_streaming_evaluation_reports_test_with_val_thresholds(setup):
    scorer, emb, results = setup
    summary, traces = SE.streaming_evaluation(scorer, results, emb, SE.StreamingConfig(), 2.0)
    assert set(summary["variants"]) == {"full"}  # zero-shot rows are left out
    full = summary["variants"]["full"]
    assert [s["seed"] for s in full["per_seed"]] == [0, 1]
    assert summary["report_split"] == "test" and summary["report_episodes"] == 3
    assert summary["report_collision_events"] == 2 and summary["note"] == ""
    overall = full["per_seed"][0]["overall"]
    assert overall["n_collision_events"] == 2 and overall["collision_free_minutes"] == 1.0
    assert set(full["per_seed"][0]["per_scenario"]) == {"highway", "merge"}
    assert set(full["mean_std"]) == set(SE.STREAM_KEYS)
    assert len(traces["full"]) == 3
    table = SE.streaming_table(summary, {"full": "VLAAD-MIL"})
    assert "2 collision events" in table and "| VLAAD-MIL | 2 |" in table
    assert "per_camera" not in full["per_seed"][0] and "Per camera" not in table  # one camera


def test_a_multi_camera_test_split_gets_a_per_camera_table(setup):
    scorer, emb, results = setup
    eps = [dataclasses.replace(e, camera="stock 600x600") if e.episode_id == "t-col2" else e
           for e in emb.episodes]  # fmt: skip
    filmed = dataclasses.replace(emb, episodes=eps)
    summary, _ = SE.streaming_evaluation(scorer, results, filmed, SE.StreamingConfig(), 2.0)
    per_camera = summary["variants"]["full"]["per_seed"][0]["per_camera"]
    assert {k: v["n_collision_events"] for k, v in per_camera.items()} == {
        "sim": 1,
        "stock 600x600": 1,
    }
    table = SE.streaming_table(summary)
    assert "Per camera" in table and "| full | stock 600x600 | 1 | 0 |" in table


def test_without_a_test_split_it_says_so(setup):
    scorer, emb, results = setup
    cfg = SE.StreamingConfig(report_split="train")
    summary, _ = SE.streaming_evaluation(scorer, results[:1], emb, cfg, 2.0)
    assert summary["report_split"] == "val" and "optimistic" in summary["note"]
    assert "Note:" in SE.streaming_table(summary)


def test_reporting_on_the_threshold_split_says_it_is_optimistic(setup):
    scorer, emb, results = setup
    cfg = SE.StreamingConfig(report_split="val")
    summary, _ = SE.streaming_evaluation(scorer, results[:1], emb, cfg, 2.0)
    assert summary["report_split"] == "val" and summary["report_episodes"] == 2
    assert "both on 'val'" in summary["note"] and "optimistic" in summary["note"]


@pytest.mark.parametrize(
    ("split", "reported"), [("val", "val"), ("test", "test"), ("held-out", "test"), ("all", "test")]
)
def test_evaluate_reports_streaming_on_the_split_it_was_asked_for(split, reported):
    parser = argparse.ArgumentParser()
    cli.add_evaluate_arguments(parser)
    args = parser.parse_args(["--run", "r", "--manifest", "m", "--split", split])
    assert cli.streaming_report_split(args.split) == reported


def test_plot_marks_the_warning(setup, tmp_path):
    scorer, emb, results = setup
    summary, traces = SE.streaming_evaluation(scorer, results[:1], emb, SE.StreamingConfig(), 2.0)
    thr = {"full": summary["variants"]["full"]["per_seed"][0]["threshold"]}
    out = SE.plot_streaming_traces(tmp_path / "streaming.png", traces, thr)
    assert out is not None and out.stat().st_size > 1000


def test_config_and_horizon():
    with pytest.raises(ValueError, match="rule"):
        SE.StreamingConfig(rule="max")
    with pytest.raises(ValueError, match="unknown keys"):
        SE.StreamingConfig.from_dict({"horizon": 1.0})
    recs = [_rec(0, "collision", "d"), _rec(1, "normal", "e")]  # collision at frame 10
    assert SE.resolve_horizon(None, recs) == 1.25  # half of 2.5 s of history
    assert SE.resolve_horizon(3.0, recs) == 3.0
    caps, ids = SE.episode_captions([], recs, None)
    assert caps is None and ids.numel() == 0


def test_run_streaming_end_to_end_on_a_written_manifest(tmp_path):
    path = write_synthetic_manifest(tmp_path, 5, 5, length=14, size=32, seed=3)
    man = load_manifest(path)
    scorer = VLAADScorer(ScorerConfig.tiny(), seed=0).eval()
    head = make_head(scorer, True, 0)
    state = {k: v for k, v in head.state_dict().items() if k.startswith(("adapter", "detector"))}
    res = [HeadResult("full", 0, True, True, 0.5, state)]
    summary, traces = SE.run_streaming(scorer, res, man, tmp_path / "cache", SE.StreamingConfig())
    n_test = sum(r.split == "test" for r in man.records)
    assert summary["report_episodes"] == n_test and summary["horizon_s"] > 0
    assert all(t.risk.size == 14 for t in traces["full"])  # one value per frame
    again, _ = SE.run_streaming(scorer, res, man, tmp_path / "cache", SE.StreamingConfig())
    assert again["variants"]["full"]["per_seed"] == summary["variants"]["full"]["per_seed"]
    SE.write_streaming(tmp_path / "run", summary, traces, {"full": "VLAAD-MIL"})
    assert "VLAAD-MIL" in (tmp_path / "run" / "streaming.md").read_text()
