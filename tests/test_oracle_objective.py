"""The recorded oracle risk: collection (``record_oracle``), stitching, the ``"oracle"`` backbone
objective and the streaming evaluation's privileged reference row."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from benchmark_scripts import benchmark
from hypothesis import given, settings
from hypothesis import strategies as st
from test_collect import TINY

from vlaad_plugin.collect import CollectConfig, collect_shard, make_shards
from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data.manifest import ClipRecord
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import BackboneTrainConfig
from vlaad_plugin.training.backbone_training import (
    BACKBONE_OBJECTIVES,
    CausalWindows,
    train_backbone,
)
from vlaad_plugin.training.cache import load_manifest
from vlaad_plugin.training.episodes import episode_oracle, stitch_episodes
from vlaad_plugin.training.streaming_eval import ORACLE_ROW, oracle_traces
from vlaad_plugin.training.synthetic import write_synthetic_manifest

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

LENGTH, SIZE = 16, 32


def _risk_of(rec) -> list[float]:
    """A made-up oracle trace: rising over the 6 frames before a collision, 0 elsewhere."""
    out = np.zeros(rec["num_frames"])
    c = rec.get("collision_frame")
    if c is not None:
        out[max(0, c - 6) : c] = np.linspace(0.1, 0.9, c - max(0, c - 6))
        out[c:] = 1.0
    return [round(float(v), 4) for v in out]


def _with_oracle(path):
    """A copy of the manifest ``path`` whose clips record `_risk_of` as their oracle risk."""
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    for rec in lines:
        rec["meta"] = {**(rec.get("meta") or {}), "oracle_risk": _risk_of(rec)}
    out = path.parent / "with_oracle.jsonl"
    out.write_text("".join(json.dumps(r) + "\n" for r in lines))
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracle")
    path = write_synthetic_manifest(root, 4, 3, length=LENGTH, size=SIZE, seed=1)
    plain = load_manifest(path)
    man = load_manifest(_with_oracle(path))
    scorer = VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"))
    train = np.array([i for i, r in enumerate(man.records) if r.split == "train"])
    return man, plain, scorer, train


# ----------------------------------------------------------------------------- collection
def test_collection_records_the_oracle_risk_per_frame_only_when_asked(tmp_path):
    config = CollectConfig(**TINY, record_oracle=True)
    assert config.to_dict()["record_oracle"] is True
    assert "record_oracle" not in CollectConfig(**TINY).to_dict()  # default: bytes as before
    shard = next(s for s in make_shards(config) if s.role == "failure")
    records = collect_shard(config, shard, tmp_path / "on")
    assert records
    for r in records:
        risk = r.meta["oracle_risk"]
        assert len(risk) == r.num_frames
        assert all(0.0 <= v <= 1.0 for v in risk)
        if r.label == "collision" and r.collision_frame is not None:
            assert risk[r.collision_frame] == 1.0  # contact: the oracle's maximum
            assert max(risk[: r.collision_frame + 1]) == 1.0
    plain = collect_shard(CollectConfig(**TINY), shard, tmp_path / "off")
    assert all("oracle_risk" not in r.meta for r in plain)
    # the same clips either way: recording reads the state, it draws nothing
    assert [r.clip_id for r in plain] == [r.clip_id for r in records]
    with pytest.raises(TypeError, match="record_oracle"):
        CollectConfig(**TINY, record_oracle="yes")


BRAKE = "model:brake,horizon_s:6"


def test_collection_records_the_oracle_its_spec_names(tmp_path, monkeypatch):
    """``oracle`` picks the recorded oracle: every frame asks it of the filmed vehicle, the
    clips are the same as with the default one, and the spec travels with the config."""
    from vlaad_plugin.collect import shards
    from vlaad_plugin.sim.oracle import OracleConfig

    config = CollectConfig(**TINY, record_oracle=True, oracle=BRAKE)
    assert config.oracle_configs() == (OracleConfig(model="brake", horizon_s=6.0),)
    assert CollectConfig(**TINY, record_oracle=True).oracle_configs() == (OracleConfig(),)
    assert CollectConfig.from_dict(config.to_dict()) == config
    assert "oracle" not in CollectConfig(**TINY, record_oracle=True).to_dict()
    shard = next(s for s in make_shards(config) if s.role == "failure")
    asked = []
    real = shards.oracle_risk
    monkeypatch.setattr(
        shards, "oracle_risk", lambda env, c, vehicle: asked.append(c) or real(env, c, vehicle)
    )
    records = collect_shard(config, shard, tmp_path / "brake")
    assert asked and set(asked) == {OracleConfig(model="brake", horizon_s=6.0)}
    for r in records:
        assert len(r.meta["oracle_risk"]) == r.num_frames
        assert all(0.0 <= v <= 1.0 for v in r.meta["oracle_risk"])
        if r.label == "collision" and r.collision_frame is not None:
            assert r.meta["oracle_risk"][r.collision_frame] == 1.0
    plain = collect_shard(CollectConfig(**TINY, record_oracle=True), shard, tmp_path / "cv")
    assert [r.clip_id for r in plain] == [r.clip_id for r in records]
    # "A+B": the mean of both risks, frame by frame (each recording rounds to 4 digits)
    mixed = config.replace(oracle=f"model:constant_velocity+{BRAKE}")
    assert [c.model for c in mixed.oracle_configs()] == ["constant_velocity", "brake"]
    both = collect_shard(mixed, shard, tmp_path / "mean")
    for m, a, b in zip(both, plain, records, strict=True):
        mean = (np.asarray(a.meta["oracle_risk"]) + np.asarray(b.meta["oracle_risk"])) / 2
        np.testing.assert_allclose(m.meta["oracle_risk"], mean, atol=1e-4)


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    [
        (dict(oracle=BRAKE), ValueError, "record_oracle is off"),
        (dict(record_oracle=True, oracle="model:takeover"), ValueError, "takeover"),
        (dict(record_oracle=True, oracle="model:brake,proposal:true"), ValueError, "proposal"),
        (dict(record_oracle=True, oracle="model:warp"), ValueError, "model"),
        (dict(record_oracle=True, oracle=f"{BRAKE}+model:takeover"), ValueError, "takeover"),
        (dict(record_oracle=True, oracle="speed:3"), ValueError, "KEY:VALUE"),
        (dict(record_oracle=True, oracle=3), TypeError, "oracle spec"),
    ],
)
def test_a_bad_recorded_oracle_is_refused_before_any_work(changes, error, match):
    with pytest.raises(error, match=match):
        CollectConfig(**TINY, **changes)


def test_record_oracle_flag_takes_an_optional_spec():
    from vlaad_plugin.collect.cli import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--preset", "smoke", "--out", "x"]
    default = config_from_args(parser.parse_args([*base, "--record-oracle"]))
    assert default.record_oracle and default.oracle == ""
    brake = config_from_args(parser.parse_args([*base, "--record-oracle", BRAKE]))
    assert brake.record_oracle and brake.oracle_configs()[0].model == "brake"
    off = config_from_args(parser.parse_args(base))
    assert not off.record_oracle and off.oracle == ""


def test_a_bad_spec_is_a_clean_cli_error(tmp_path, capsys):
    from vlaad_plugin.cli import main

    base = ["collect", "--preset", "smoke", "--out", str(tmp_path / "x"), "--no-progress"]
    assert main([*base, "--set", f"oracle={BRAKE}"]) == 2
    assert "use --record-oracle model:brake" in capsys.readouterr().err
    assert main([*base, "--record-oracle", "model:warp"]) == 2
    assert "model" in capsys.readouterr().err and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- stitching
@settings(max_examples=40, deadline=None)
@given(
    length=st.integers(8, 60),
    clip=st.integers(2, 12),
    starts=st.lists(st.integers(0, 59), min_size=1, max_size=6),
    seed=st.integers(0, 2**16),
)
def test_stitched_oracle_equals_the_episode_trace(length, clip, starts, seed):
    """Clips cut anywhere from one episode reassemble its per-frame oracle risk exactly."""
    truth = np.random.default_rng(seed).random(length).astype(np.float32)
    records = []
    for k, s in enumerate(sorted({min(s, length - clip) for s in starts if clip <= length})):
        records.append(
            ClipRecord(
                clip_id=f"ep-n{k}",
                frames=f"clips/ep-n{k}.avi",
                label="normal",
                caption="c",
                split="train",
                num_frames=clip,
                parent_id="ep-n",
                meta={"episode_start_frame": s, "oracle_risk": truth[s : s + clip].tolist()},
            )
        )
    for ep in stitch_episodes(records):
        got = episode_oracle(ep)
        np.testing.assert_array_equal(got, truth[ep.start : ep.start + ep.length])


def test_episode_without_a_recorded_oracle_gives_none(data):
    _, plain, _, _ = data
    assert all(episode_oracle(ep) is None for ep in stitch_episodes(plain.records))


# ----------------------------------------------------------------------------- objective
def test_oracle_objective_is_a_choice():
    assert "oracle" in BACKBONE_OBJECTIVES
    assert BackboneTrainConfig(objective="oracle").objective == "oracle"


def test_oracle_windows_target_the_risk_at_their_last_frame(data):
    man, _, scorer, train = data
    cw = CausalWindows(scorer, man, man.records, train, 1.0, False, oracle=True)
    for e, t in cw.pos:
        assert cw.targets[e][t] > 0
    for e, t in cw.neg:
        assert cw.targets[e][t] == 0
    for e, j in enumerate(cw.caption_row):  # every window before impact, none at or after it
        rec = man.records[train[j]]
        risk = np.asarray(rec.meta["oracle_risk"], np.float32)
        np.testing.assert_array_equal(cw.targets[e], risk)
        ends = {t for ee, t in np.concatenate([cw.pos, cw.neg]) if ee == e}
        last = rec.collision_frame if rec.collision_frame is not None else LENGTH
        assert ends == set(range(last))
    x, y, _ = cw.draw(np.random.default_rng(0), 4)
    assert x.shape[0] == 8 and bool((y[:4] > 0).all()) and bool((y[4:] == 0).all())
    assert y.dtype == torch.float32 and float(y.max()) <= 1.0


def test_oracle_objective_without_a_recording_says_how_to_get_one(data):
    _, plain, scorer, _ = data
    train = np.array([i for i, r in enumerate(plain.records) if r.split == "train"])
    with pytest.raises(ValueError, match="--record-oracle"):
        CausalWindows(scorer, plain, plain.records, train, 1.0, False, oracle=True)


def test_oracle_objective_trains_the_video_encoder(data):
    man, _, scorer, train = data
    captions = torch.randn(len(man.records), scorer.config.text_dim)
    before = {n: p.clone() for n, p in scorer.video_encoder.state_dict().items()}
    config = BackboneTrainConfig(steps=2, batch_clips=2, objective="oracle")
    info = train_backbone(scorer, man, train, man.records, captions, config, seed=0,
                          progress=False)  # fmt: skip
    assert info["steps"] == 2 and np.isfinite(info["final_loss"])
    after = scorer.video_encoder.state_dict()
    assert any(not torch.equal(before[n], after[n]) for n in before)
    assert not any(p.requires_grad for p in scorer.video_encoder.parameters())


# ----------------------------------------------------------------------------- reference row
def test_oracle_reference_traces_are_the_recorded_risk(data):
    man, plain, _, _ = data
    eps = stitch_episodes(man.records)
    traces = oracle_traces(eps, range(len(eps)))
    assert ORACLE_ROW == "oracle" and len(traces) == len(eps)
    for tr, ep in zip(traces, eps, strict=True):
        np.testing.assert_array_equal(tr.risk, episode_oracle(ep).astype(np.float64))
        assert tr.collision_tick == ep.collision_frame and tr.hz == ep.fps
    none = stitch_episodes(plain.records)
    assert oracle_traces(none, range(len(none))) is None


# ----------------------------------------------------------------------------- redraw
def _same(a, b) -> bool:
    """Equal after a JSON round trip, NaN equal to NaN."""
    a, b = json.loads(json.dumps(a)), json.loads(json.dumps(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return a == b


def test_redraw_draws_chosen_heads_beside_the_oracle(tmp_path):
    from vlaad_plugin.cli import main as vlaad
    from vlaad_plugin.training import streaming_eval as SE

    path = write_synthetic_manifest(tmp_path / "ds", 10, 10, length=LENGTH, size=SIZE, seed=0)
    man = load_manifest(_with_oracle(path))
    run = tmp_path / "run"
    args = ["--preset", "tiny", "--backbone-steps", "2", "--backbone-batch", "2", "--epochs",
            "2", "--seeds", "1", "--variants", "full,anticipation", "--quiet", "--threads", "1",
            "--backbone-objective", "oracle", "--no-plots"]  # fmt: skip
    assert vlaad(["train", "--manifest", str(man.path), "--out", str(run), *args]) == 0
    summary = json.loads((run / "metrics.json").read_text())["streaming"]
    assert ORACLE_ROW in summary["variants"]  # the reference row of a recorded collection
    # the oracle row alone, from the manifest (no scorer, no embedding): the same figures
    alone, _ = SE.oracle_streaming(man.records)
    assert _same(alone["variants"][ORACLE_ROW], summary["variants"][ORACLE_ROW])
    with pytest.raises(ValueError, match="--record-oracle"):
        SE.oracle_streaming(load_manifest(path).records)
    compare = benchmark("compare_recorded_oracles")
    out = tmp_path / "oracles.json"
    assert compare.main([f"synthetic={man.path}", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    test = alone["variants"][ORACLE_ROW]["per_seed"][0]["overall"]
    assert _same(doc["oracles"]["synthetic"]["test"], {k: test[k] for k in compare.FIGURES})
    # NAME=A+B: the mean of two recordings of the same clips; other clips are refused
    lines = [json.loads(line) for line in man.path.read_text().splitlines()]
    for rec in lines:
        rec["meta"]["oracle_risk"] = [v / 2 for v in rec["meta"]["oracle_risk"]]
    half = man.path.parent / "half.jsonl"
    half.write_text("".join(json.dumps(r) + "\n" for r in lines))
    mean = compare.mean_records([man.path, half])
    for m, r in zip(mean, man.records, strict=True):
        np.testing.assert_allclose(m.meta["oracle_risk"], np.asarray(r.meta["oracle_risk"]) * 0.75)
    assert compare.main([f"mean={man.path}+{half}"]) == 0
    other = man.path.parent / "other.jsonl"
    other.write_text("".join(json.dumps(r) + "\n" for r in lines[1:]))
    with pytest.raises(ValueError, match="not the clips"):
        compare.mean_records([man.path, other])
    png = tmp_path / "traces.png"
    assert SE.main([str(run), str(man.path), str(png), "--variants", "anticipation"]) == 0
    assert png.stat().st_size > 0
    assert SE.main([str(run), str(man.path), str(png), "--variants", "no_mil"]) == 2
