"""`vlaad collect-stock`: clips from highway-env's own envs, one driver for every clip."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from vlaad_plugin.cli import main  # noqa: E402
from vlaad_plugin.collect.stock_envs import (  # noqa: E402
    SOURCE,
    StockCollectConfig,
    collect_stock,
    stock_episode,
)
from vlaad_plugin.data import load_clip  # noqa: E402
from vlaad_plugin.training.cache import load_manifest  # noqa: E402
from vlaad_plugin.training.episodes import episode_camera, stitch_episodes  # noqa: E402
from vlaad_plugin.training.frame_stats import describe_source  # noqa: E402

# merge-v0 seed 3000 drives 40 frames without a crash and highway-fast-v0 seed 3031 crashes at
# frame 37 (measured with highway-env 1.12.1), so the two cover both kinds of clip
TINY = {"max_frames": 40, "clip_frames": 12, "augment": 1, "normal_clips_per_episode": 1,
        "normal_stride_frames": 6, "base_range_s": [1.0, 2.0], "normal_margin_s": 1.0}  # fmt: skip


def test_config_is_validated_with_clear_messages():
    with pytest.raises(ValueError, match="env_ids: expected names from"):
        StockCollectConfig(env_ids=("parking-v0",))
    with pytest.raises(ValueError, match="the train and val seeds overlap"):
        StockCollectConfig(train_seeds=(3000, 10), val_seeds=(3005, 2))
    with pytest.raises(ValueError, match="train_seeds: expected at least one episode"):
        StockCollectConfig(train_seeds=(3000, 0))
    with pytest.raises(ValueError, match=r"clip_frames \(40\) exceeds max_frames \(20\)"):
        StockCollectConfig(max_frames=20)
    with pytest.raises(ValueError, match="driver: expected one of"):
        StockCollectConfig(driver="expert")
    with pytest.raises(ValueError, match="normal_margin_s: expected"):
        StockCollectConfig(normal_margin_s=-1.0)
    with pytest.raises(ValueError, match="frame_format: expected one of"):
        StockCollectConfig(frame_format=".mp4")
    with pytest.raises(ValueError, match="unknown keys"):
        StockCollectConfig.from_dict({"envs": ["merge-v0"]})
    cfg = StockCollectConfig(env_ids=("merge-v0",), train_seeds=(3, 2), val_seeds=(9, 1))
    assert cfg.episodes() == [("train", "merge-v0", 3), ("train", "merge-v0", 4),
                              ("val", "merge-v0", 9)]  # fmt: skip
    assert StockCollectConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_an_episode_depends_on_its_env_and_seed_only():
    """intersection-v0's reset changes IDMVehicle's class constants; they are restored, so an
    episode driven after an intersection episode is the one driven first."""
    from highway_env.vehicle.behavior import IDMVehicle

    before = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    first = stock_episode("merge-v0", 3001, 12)
    stock_episode("intersection-v0", 3001, 6)
    assert {k: v for k, v in vars(IDMVehicle).items() if k.isupper()} == before
    again = stock_episode("merge-v0", 3001, 12)
    assert np.array_equal(first.frames, again.frames) and first.crash == again.crash
    assert first.frames.shape[1:] == (150, 600, 3) and first.frames.dtype == np.uint8
    assert first.camera["screen_height"] == 150 and first.camera["family"] == "stock"
    with pytest.raises(ValueError, match="driver expected one of"):
        stock_episode("merge-v0", 1, 4, driver="expert")


def test_another_scaling_films_the_same_episode():
    """The viewer's scaling changes the pixels only: the crash, the scene facts and the frame
    size stay (highway-fast-v0 seed 3031 crashes at frame 37)."""
    stock = stock_episode("highway-fast-v0", 3031, 40)
    near = stock_episode("highway-fast-v0", 3031, 40, scaling=1.25)
    assert stock.crash == near.crash == 37 and stock.facts == near.facts
    assert near.frames.shape == stock.frames.shape and not np.array_equal(near.frames, stock.frames)
    assert near.camera["scaling"] == pytest.approx(1.25 * stock.camera["scaling"])
    for bad in (0, -1.0, float("inf"), float("nan"), True, "2"):
        with pytest.raises(ValueError, match="scaling expected a finite number > 0"):
            stock_episode("merge-v0", 1, 4, scaling=bad)


def test_collection_writes_a_trainable_manifest_and_resumes_exactly(tmp_path):
    cfg = StockCollectConfig(env_ids=("highway-fast-v0", "merge-v0"), train_seeds=(3031, 1),
                             val_seeds=(3000, 1), **TINY)  # fmt: skip
    full = collect_stock(cfg, tmp_path / "full", progress=False)
    assert full["cuts_dropped"] == 0  # the crash at 37 leaves room for every cut
    early = collect_stock(cfg.replace(env_ids=("highway-fast-v0",), val_seeds=(0, 0),
                                      clip_frames=40, base_range_s=(9.5, 9.75)),
                          tmp_path / "early", progress=False)  # fmt: skip
    assert early["cuts_dropped"] == 1  # the base cut needs 38+ frames before the crash at 37
    assert early["clips_total"] == 1  # the re-cut
    card = (tmp_path / "early" / "DATASET.md").read_text()  # the dataset card counts the drop
    assert "collision events: 1; 1 collision cuts dropped" in card
    assert "- train crashes: highway-fast-v0 1/1 episodes" in card
    assert "filmed by their own viewer (highway-fast-v0 150x600) at 4 Hz" in card
    assert "| Training | 1 | 0 | 0 | 1 | 1 | yes | 40 |" in card
    assert json.loads(card.split("```json")[1].split("```")[0])["base_range_s"] == [9.5, 9.75]
    assert full["crashes"] == {"train": {"highway-fast-v0": [1, 1], "merge-v0": [0, 1]},
                               "val": {"highway-fast-v0": [0, 1], "merge-v0": [0, 1]}}  # fmt: skip
    man = load_manifest(tmp_path / "full" / "manifest.jsonl")
    recs = {r.clip_id: r for r in man.records}
    crash = [r for r in recs.values() if r.label == "collision"]
    assert {r.clip_id for r in crash} == {"train-highway-fast-v0-s3031-c0",
                                          "train-highway-fast-v0-s3031-c0a1"}  # fmt: skip
    assert all(r.infraction["type"] == "vehicle" and r.source == SOURCE for r in crash)
    assert describe_source(crash) == "stock highway-env renders of highway-env's own envs"
    # the normal clip of the crashing episode ends >= normal_margin_s before the crash
    normal = recs["train-highway-fast-v0-s3031-n0"]
    assert normal.meta["episode_start_frame"] + 12 <= 37 - 4
    # frames go on after the crash, so every cut fits: the episode is 38 + 10 frames
    assert {r.meta["episode_frames"] for r in crash} == {48}
    for r in recs.values():
        clip = load_clip(r, man.root)
        assert clip.shape == (12, *r.meta["frame_size"], 3)
        assert episode_camera(r) == f"stock {r.meta['frame_size'][0]}x{r.meta['frame_size'][1]}"
    # the crashing episode's stretches all place the collision at the crash
    eps = [e for e in stitch_episodes(man.records) if e.collision_frame is not None]
    assert {(e.start + e.collision_frame, e.scenario) for e in eps} == {(37, "highway-fast-v0")}
    # killed after the second episode's clip but before its log entry, mid-way through the third
    # episode's line: the resume re-runs episodes 2-4, skips the clip it has, gives the same bytes
    part = tmp_path / "part"
    shutil.copytree(tmp_path / "full", part)
    log = json.loads((part / "episodes.json").read_text())
    (part / "episodes.json").write_text(json.dumps(log[:1]))
    lines = (part / "manifest.jsonl").read_text().splitlines(keepends=True)
    assert len(lines) == 6  # 3 clips of the crash episode, 1 per crash-free episode
    (part / "manifest.jsonl").write_text("".join(lines[:4]) + lines[4][:15])  # a torn line
    again = collect_stock(cfg, part, resume=True, progress=False)
    assert again["episodes_run"] == 3
    full_bytes = (tmp_path / "full" / "manifest.jsonl").read_bytes()
    assert (part / "manifest.jsonl").read_bytes() == full_bytes
    with pytest.raises(ValueError, match="written by a different config"):
        collect_stock(cfg.replace(augment=2), part, resume=True, progress=False)
    before = (part / "collect_config.json").read_bytes()
    with pytest.raises(FileExistsError):  # a fresh run over a collection, refused untouched
        collect_stock(cfg.replace(augment=2), part, progress=False)
    assert (part / "collect_config.json").read_bytes() == before


def test_workers_and_a_scaling_range_give_the_same_collection(tmp_path):
    """Two processes write what one writes, byte for byte; each episode's viewer scaling is
    drawn from the range by its env and seed alone, and the card says so."""
    cfg = StockCollectConfig(env_ids=("highway-fast-v0", "merge-v0"), train_seeds=(3031, 1),
                             val_seeds=(3000, 1), scaling_range=(0.8, 1.25), **TINY)  # fmt: skip
    one = collect_stock(cfg, tmp_path / "one", progress=False)
    two = collect_stock(cfg, tmp_path / "two", progress=False, workers=2)
    assert one["clips_total"] == two["clips_total"] == 6
    for name in ("manifest.jsonl", "episodes.json", "DATASET.md"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    man = load_manifest(tmp_path / "two" / "manifest.jsonl")
    stock = {"highway-fast-v0": 5.5, "merge-v0": 5.5}  # px/m, the envs' stock viewers
    for r in man.records:
        factor = cfg.episode_scaling(r.scenario, r.seed)
        assert 0.8 <= factor <= 1.25 and factor != 1.0
        assert r.meta["camera"]["scaling"] == pytest.approx(stock[r.scenario] * factor)
        name = f"clips/{r.clip_id}.avi"
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    assert (
        "scaling drawn log-uniformly per episode from 0.8-1.25"
        in (tmp_path / "two" / "DATASET.md").read_text()
    )
    assert StockCollectConfig().episode_scaling("merge-v0", 3) == 1.0  # (1, 1): stock exactly
    for bad in ((0, 1), (1.25, 0.8), (1, float("inf")), (1,)):
        with pytest.raises(ValueError, match="scaling_range: expected"):
            StockCollectConfig(scaling_range=bad)
    with pytest.raises(ValueError, match="workers: expected an int >= 1"):
        collect_stock(cfg, tmp_path / "bad", progress=False, workers=0)
    assert not (tmp_path / "bad").exists()


def test_cli(tmp_path, capsys):
    out = tmp_path / "c"
    args = ["collect-stock", "--out", str(out), "--env", "merge-v0", "--train-seeds", "3000", "1",
            "--val-seeds", "4000", "0", "--no-progress",
            *(f"--set={k}={json.dumps(v)}" for k, v in TINY.items())]  # fmt: skip
    assert main(args) == 0
    assert "collected 1 new clips" in capsys.readouterr().out
    saved = StockCollectConfig.from_dict(json.loads((out / "collect_config.json").read_text()))
    assert saved.env_ids == ("merge-v0",) and saved.val_seeds == (4000, 0)
    no_train = [*args[:5], "--train-seeds", "3000", "0", "--out", str(tmp_path / "d")]
    with pytest.raises(ValueError, match="train_seeds: expected at least one episode"):
        main(no_train)


def test_a_process_that_rendered_still_dies_on_sigterm():
    """SDL's signal handlers swallow SIGTERM and SIGINT once pygame has started; importing
    vlaad_plugin.sim switches them off, so `kill` and Ctrl-C stop a collection."""
    import subprocess
    import sys

    code = (
        "import os, signal, time\n"
        "import gymnasium as gym\n"
        "import vlaad_plugin.collect.stock_envs\n"
        "env = gym.make('merge-v0', render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "env.render()\n"  # pygame and SDL are up (until env.close())
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(5)\n"
        "print('survived SIGTERM')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == -15 and "survived" not in done.stdout, done.stderr[-2000:]
