"""Collection: clip cutting, captions (templates + Ollama stub), determinism, kill -9 and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.collect import (
    PARAPHRASE_PROMPT,
    SUMMARISE_PROMPT,
    Captioner,
    CollectConfig,
    OllamaClient,
    collect,
    collect_shard,
    collision_caption,
    collision_cuts,
    make_shards,
    normal_caption,
    normal_windows,
    position_range,
)
from vlaad_plugin.data import load_clip, read_manifest

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

# One scenario, 4 Hz clocks, 12-frame clips at 32 px: a few seconds of simulation per shard.
TINY = dict(
    name="tiny",
    scenarios=("highway-blocked",),
    train_variants=(0,),
    val_variants=(3,),
    failure_episodes=2,
    val_failure_episodes=1,
    normal_episodes=1,
    val_normal_episodes=0,
    failure_max_s=10.0,
    normal_episode_s=4.0,
    normal_stride_frames=4,
    normal_clips_per_episode=2,
    clip_frames=12,
    control_hz=4,
    simulation_hz=4,
    frame_size=32,
    augment=2,
    base_range_s=(0.75, 2.25),
)

BASE = position_range(40, 2.5, 7.5, in_seconds=True, fps=4.0)
AUG = position_range(40, 0.1, 0.9, in_seconds=False, fps=4.0)


def test_paper_position_ranges():
    assert BASE == (10, 30)  # collision between 2.5 s and 7.5 s of a 10 s clip at 4 Hz
    assert AUG == (4, 36)  # uniform in [0.1, 0.9] of 40 frames


@settings(max_examples=60, deadline=None)
@given(c=st.integers(0, 200), extra=st.integers(0, 200), seed=st.integers(0, 2**16))
def test_cuts_stay_inside_episode_and_ranges(c, extra, seed):
    n = c + 1 + extra
    cuts, dropped = collision_cuts(
        c,
        n,
        clip_frames=40,
        base_range=BASE,
        aug_range=AUG,
        augment=5,
        rng=np.random.default_rng(seed),
    )
    assert len(cuts) + dropped == 6
    for cut in cuts:
        assert cut.start >= 0 and cut.start + 40 <= n  # never padded
        assert cut.start + cut.position == c  # the collision frame lands where recorded
        lo, hi = AUG if cut.augmented else BASE
        assert lo <= cut.position <= hi
    if c >= 36 and n - c >= 36:  # room on both sides: nothing dropped
        assert dropped == 0


def test_cut_boundaries_near_episode_start_and_end():
    rng = np.random.default_rng(0)
    cuts, dropped = collision_cuts(
        3, 100, clip_frames=40, base_range=BASE, aug_range=AUG, augment=5, rng=rng
    )
    assert cuts == [] and dropped == 6  # collision before frame 4: no cut possible
    cuts, _ = collision_cuts(
        6, 100, clip_frames=40, base_range=BASE, aug_range=AUG, augment=5, rng=rng
    )
    assert [c.index for c in cuts] == [1, 2, 3, 4, 5] and all(c.position in (4, 5, 6) for c in cuts)
    cuts, _ = collision_cuts(
        50, 60, clip_frames=40, base_range=BASE, aug_range=AUG, augment=5, rng=rng
    )
    assert all(c.position >= 30 for c in cuts)  # only 10 frames after: collision late in the clip
    assert {c.index for c in cuts} >= {0}
    with pytest.raises(ValueError, match=r"collision_frame: expected in \[0, 9\], got 10"):
        collision_cuts(
            10, 10, clip_frames=4, base_range=(0, 3), aug_range=(0, 3), augment=0, rng=rng
        )


def test_normal_windows():
    w = normal_windows(100, clip_frames=40, stride=20, limit=10)
    assert [c.start for c in w] == [0, 20, 40, 60]
    assert len(normal_windows(100, clip_frames=40, stride=20, limit=2)) == 2
    assert normal_windows(39, clip_frames=40, stride=20, limit=5) == []


def _facts(n=12, speed=20.0, near=3):
    return [
        {
            "speed": speed,
            "heading": 0.0,
            "lane": ["0", "1", 1],
            "lanes": 3,
            "lane_id": 1,
            "near": near,
            "pedestrians": 0,
            "front_gap": 25.0,
        }
        for _ in range(n)
    ]


def test_captions_vary_and_share_vocabulary():
    inf = {
        "type": "vehicle",
        "rel_position": [5.0, 0.1],
        "ego_speed": 20.0,
        "other_speed": 5.0,
        "message": "m",
        "scenario": "highway/v0",
    }
    normals = {normal_caption(_facts(), "motorway", np.random.default_rng(s)) for s in range(30)}
    crashes = {
        collision_caption(inf, _facts(), "motorway", np.random.default_rng(s)) for s in range(30)
    }
    assert len(normals) >= 10 and len(crashes) >= 10  # not one fixed sentence per label
    first_words = lambda caps: {" ".join(c.split()[:2]) for c in caps}  # noqa: E731
    assert first_words(normals) & first_words(crashes)  # same openings for both labels
    assert all("ahead" in c or "a car" in c for c in crashes)
    assert normal_caption(_facts(), "motorway", np.random.default_rng(1)) == normal_caption(
        _facts(), "motorway", np.random.default_rng(1)
    )


class _Stub(BaseHTTPRequestHandler):
    calls: list = []

    def do_POST(self):  # noqa: N802
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        _Stub.calls.append(body)
        text = (
            "The ego car drives on calmly."
            if "Paraphrase" in body["prompt"]
            else "Summary of the clip."
        )
        data = json.dumps({"model": body["model"], "response": text, "done": True}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, *args):
        pass


def test_ollama_client_against_stub_server():
    server = HTTPServer(("127.0.0.1", 0), _Stub)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        _Stub.calls.clear()
        client = OllamaClient(f"http://127.0.0.1:{server.server_port}", timeout_s=5)
        cap = Captioner(client)
        rng = np.random.default_rng(0)
        out = [cap.normal(_facts(), "motorway", rng) for _ in range(6)]
        assert out[0] == "The ego car drives on calmly."
        assert cap.llm_captions == 6 and not cap.llm_failed
        prompts = [c["prompt"] for c in _Stub.calls]
        assert (
            prompts[0].startswith(SUMMARISE_PROMPT.split("{")[0])
            and "motorway: speed 72 km/h" in prompts[0]
        )
        assert (
            prompts[1].startswith(PARAPHRASE_PROMPT.split("{")[0])
            and "The word drive must be" in prompts[1]
        )
        assert {c["model"] for c in _Stub.calls} == {
            "llama3.2:3b",
            "gemma2:2b",
        }  # both models sampled
        assert all(c["stream"] is False for c in _Stub.calls)
    finally:
        server.shutdown()


def test_ollama_fallback_warns_once():
    server = HTTPServer(("127.0.0.1", 0), _Stub)
    port = server.server_port
    server.server_close()  # nothing listens there now
    cap = Captioner(OllamaClient(f"http://127.0.0.1:{port}", timeout_s=1))
    with pytest.warns(UserWarning, match="falling back to templates"):
        text = cap.normal(_facts(), "motorway", np.random.default_rng(3))
    assert text == normal_caption(_facts(), "motorway", np.random.default_rng(3))
    assert cap.llm_failed
    with pytest.raises(ValueError, match="expected a localhost server"):
        OllamaClient("http://example.com:11434")


def test_config_validation():
    with pytest.raises(ValueError, match="must be disjoint"):
        CollectConfig(train_variants=(0, 1), val_variants=(1,))
    with pytest.raises(ValueError, match=r"CollectConfig: unknown keys \['episodes'\]"):
        CollectConfig.from_dict({"episodes": 3})
    with pytest.raises(ValueError, match="CollectConfig.scenarios"):
        CollectConfig(scenarios=("highway", "moon"))
    with pytest.raises(ValueError, match="frame_hz must divide control_hz"):
        CollectConfig(**{**TINY, "control_hz": 6, "simulation_hz": 6})
    cfg = CollectConfig(**TINY)
    assert CollectConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.rates.frame_stride == int(cfg.control_hz / cfg.frame_hz)
    shards = make_shards(cfg)
    train_seeds = {s.seed for s in shards if s.split == "train"}
    val_seeds = {s.seed for s in shards if s.split == "val"}
    assert not train_seeds & val_seeds
    assert {s.variant for s in shards if s.split == "val"} == {3}


def test_collect_shard_records_and_determinism(tmp_path):
    cfg = CollectConfig(**TINY)
    for shard in [s for s in make_shards(cfg) if s.role == "failure"]:
        recs = collect_shard(cfg, shard, tmp_path / "a")
        if recs:
            break
    again = collect_shard(cfg, shard, tmp_path / "b")
    assert [r.to_json() for r in recs] == [r.to_json() for r in again]
    col = [r for r in recs if r.label == "collision"]
    assert col, "the degraded agent did not crash in this seeded shard"
    for r in col:
        inf = r.infraction
        assert {"type", "frame", "message", "scenario"} <= set(inf)
        assert inf["frame"] == r.meta["episode_start_frame"] + r.collision_frame
        frames = load_clip(r, tmp_path / "a")
        assert frames.shape == (12, 32, 32, 3)
        np.testing.assert_array_equal(frames, load_clip(r, tmp_path / "b"))
    assert sum(not r.augmented for r in col) <= 1


_CHILD = textwrap.dedent(
    """
    import json, sys
    from vlaad_plugin.collect import CollectConfig, collect
    collect(CollectConfig(**json.loads(sys.argv[1])), sys.argv[2], resume=sys.argv[3] == "1", progress=False)
    """
)


def test_kill_minus_9_then_resume_matches_uninterrupted_run(tmp_path):
    cfg = CollectConfig(**TINY)
    full = tmp_path / "full"
    collect(cfg, full, progress=False)
    killed = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, json.dumps(cfg.to_dict()), str(killed), "0"], env=env
    )
    manifest = killed / "manifest.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.exists() and manifest.stat().st_size > 0:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the collection finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL  # it died of the kill, not of its own accord
    partial = read_manifest(manifest) if manifest.exists() else []
    with pytest.raises(FileExistsError, match="--resume"):
        collect(cfg, killed, progress=False)
    summary = collect(cfg, killed, resume=True, progress=False)
    # everything the killed run finished is kept; only the rest is written now
    assert summary.clips_written == summary.clips_total - len(partial)
    assert summary.clips_written > 0  # the kill interrupted the collection mid-way
    a = (full / "manifest.jsonl").read_text()
    b = manifest.read_text()
    assert a == b  # no duplicates, nothing lost, same order: identical manifest
    assert len(partial) <= len(read_manifest(manifest))
    for rec in read_manifest(manifest):
        np.testing.assert_array_equal(load_clip(rec, full), load_clip(rec, killed))
    assert not list((killed / "clips").glob(".*tmp*"))
    card = (killed / "DATASET.md").read_text()
    assert (
        "| Split | Veh. Coll. | Ped. Coll. | Lay. Coll. | Total Clips | Unique Scenarios | Captions | Frames |"
        in card
    )
    assert "highway-blocked/v3" in card  # the held-out configuration is listed
    with pytest.raises(ValueError, match="different config"):
        collect(cfg.replace(seed=1), killed, resume=True, progress=False)


def test_cli_smoke_options(tmp_path):
    from vlaad_plugin.cli import main

    out = tmp_path / "cli"
    overrides = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items() if k != "name"]
    overrides = [o for o in overrides if "failure_episodes=" not in o or "val_" in o] + [
        "--set=failure_episodes=1"
    ]
    rc = main(["collect", "--preset", "smoke", "--out", str(out), "--no-progress", *overrides])
    assert rc == 0
    recs = read_manifest(out / "manifest.jsonl")
    assert {r.split for r in recs} <= {"train", "val"} and recs
    assert json.loads((out / "collect_config.json").read_text())["failure_episodes"] == 1
    assert Path(out / "DATASET.md").exists()


def test_multi_agent_shard_gives_one_clip_stream_per_vehicle(tmp_path):
    cfg = CollectConfig(
        **{**TINY, "failure_episodes": 0, "normal_episodes": 0, "val_failure_episodes": 0}
    )
    cfg = cfg.replace(
        multi_agent_episodes=3, multi_agent_scenarios=("highway",), failure_max_s=16.0
    )
    shards = make_shards(cfg)
    assert [s.agents for s in shards] == [2, 2, 2] and shards[0].shard_id.endswith("-x2")
    for shard in shards:  # seeded: the first one whose drivers crash
        recs = collect_shard(cfg, shard, tmp_path)
        if recs:
            break
    assert recs, "no degraded driver crashed"
    by_agent = {r.meta["agent_index"] for r in recs}
    for r in recs:
        assert r.clip_id.split("-")[-2] == f"a{r.meta['agent_index']}"
        assert r.infraction["agent"] == r.meta["agent_index"]
        assert r.source == "highway-env-multiagent"
        assert load_clip(r, tmp_path).shape == (12, 32, 32, 3)
    assert by_agent <= {0, 1}
