"""Scale-out: Ray shards with a killed worker, and torchrun/DDP training vs one process.

One local Ray instance (2 CPUs, localhost, no dashboard) serves the whole module: its start-up is
the slow part (~10 s here).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin import executors as EX
from vlaad_plugin.collect.runner import run_shards
from vlaad_plugin.data import read_frames, read_manifest
from vlaad_plugin.distributed import ddp
from vlaad_plugin.distributed.smoke import KillOnce, hashed_caption_embeddings, synthetic_shard

SHARDS = [("highway", 0), ("merge", 0), ("highway", 1), ("roundabout", 2)]


@pytest.fixture(scope="module")
def ray_exec():
    pytest.importorskip("ray")
    ex = EX.RayExecutor(None, num_cpus=2, max_retries=2)
    yield ex
    ex.shutdown()


# ------------------------------------------------------------------------------ no Ray needed


@pytest.mark.parametrize(
    "address",
    ["", "localhost", "host:port", 6379],
)
def test_bad_ray_address_is_explained(address):
    with pytest.raises(ValueError, match="ray address: expected"):
        EX._check_address(address)


@pytest.mark.parametrize("address", [None, "local", "auto", "10.0.0.1:6379", "ray://head:10001"])
def test_good_ray_addresses(address):
    assert EX._check_address(address) == (None if address in (None, "local") else address)


def test_executor_arguments_parse():
    p = argparse.ArgumentParser()
    EX.add_executor_arguments(p)
    a = p.parse_args(["--ray-address", "auto", "--max-retries", "5"])
    assert (a.executor, a.ray_address, a.max_retries) == ("process", "auto", 5)
    assert p.parse_args(["--executor", "ray"]).executor == "ray"
    assert EX.executor_from_args(p.parse_args([])) is None  # the caller's local default
    with pytest.raises(ValueError, match=r"--executor: expected one of \('process', 'ray'\)"):
        EX.executor_from_args(argparse.Namespace(executor="dask"))


def test_run_shards_in_process_reports_failed_shards_and_keeps_the_rest(tmp_path):
    def fn(shard):
        if shard == SHARDS[1]:
            raise OSError("disk full")
        return synthetic_shard(shard, out_dir=tmp_path)

    man = tmp_path / "manifest.jsonl"
    with pytest.raises(RuntimeError, match=r"1 of 4 shards failed: \('merge', 0\)") as info:
        run_shards(fn, SHARDS, manifest=man, progress=False)
    assert isinstance(info.value.__cause__, OSError)
    ids = [r.clip_id for r in read_manifest(man)]
    assert ids == ["highway_s0_c0", "highway_s0_c1", "highway_s1_c0", "highway_s1_c1",
                   "roundabout_s2_c0", "roundabout_s2_c1"]  # fmt: skip
    # resume fills in only the missing shard
    run_shards(functools.partial(synthetic_shard, out_dir=tmp_path), SHARDS, manifest=man,
                  progress=False)  # fmt: skip
    assert len(read_manifest(man)) == 8


# ------------------------------------------------------------------------------------- Ray


def test_ray_executor_is_a_drop_in_executor(ray_exec):
    assert isinstance(ray_exec, cf.Executor)
    # Task functions must be importable by the workers: builtins here, package functions in use.
    assert list(ray_exec.map(pow, range(5), [2] * 5)) == [0, 1, 4, 9, 16]
    fut = ray_exec.submit(int, "x3")
    with pytest.raises(ValueError, match="invalid literal"):  # the task's own exception class
        fut.result(timeout=60)


def _killing(executor, marker, after_s):
    """An ``executor(fn, items)`` whose first task's worker is SIGKILLed ``after_s`` into it."""

    def run(fn, items):
        return executor(KillOnce(fn, marker=marker, after_s=after_s), items)

    return run


# A few seconds of simulation in all: one scenario, 4 Hz clocks, 12-frame clips at 32 px.
RAY_COLLECT = dict(
    name="ray-smoke", scenarios=("highway-blocked",), train_variants=(0,), val_variants=(3,),
    failure_episodes=2, val_failure_episodes=1, normal_episodes=1, val_normal_episodes=1,
    failure_max_s=6.0, normal_episode_s=4.0, normal_stride_frames=4, normal_clips_per_episode=1,
    clip_frames=12, control_hz=4, simulation_hz=4, frame_size=32, augment=1,
    base_range_s=(0.75, 2.25),
)  # fmt: skip


def test_ray_smoke_collection_with_a_killed_worker_equals_one_process(tmp_path, ray_exec):
    collect_mod = pytest.importorskip("vlaad_plugin.collect")
    from vlaad_plugin.executors import SerialExecutor

    cfg = collect_mod.CollectConfig(**RAY_COLLECT)
    one, ray = tmp_path / "one", tmp_path / "ray"
    collect_mod.collect(cfg, one, executor=SerialExecutor(), progress=False)
    marker = tmp_path / "killed.pid"
    summary = collect_mod.collect(cfg, ray, executor=_killing(ray_exec, marker, 0.3),
                                  progress=False)  # fmt: skip
    assert marker.exists(), "the fault was not injected"
    assert summary.shards_run == summary.shards_total
    records = read_manifest(ray / "manifest.jsonl")  # raises on a duplicate clip id
    assert records and {r.label for r in records} >= {"normal"}
    assert (ray / "manifest.jsonl").read_bytes() == (one / "manifest.jsonl").read_bytes()
    for rec in records:
        assert np.array_equal(read_frames(ray / rec.frames), read_frames(one / rec.frames))
    assert not list((ray / "clips").glob(".*tmp*"))


def test_ray_closed_loop_evaluation_with_a_killed_worker_equals_one_process(tmp_path, ray_exec):
    rollout = pytest.importorskip("vlaad_plugin.closedloop.rollout")
    from vlaad_plugin.closedloop.routes import make_routes
    from vlaad_plugin.executors import SerialExecutor

    routes = make_routes(["highway-blocked/v3"], 2, duration_s=3.0)
    cfg = rollout.RolloutConfig(control_hz=4, frame_size=32, frame_stride=1, record_risk=False)
    agents = {"keep": rollout.ConstantAgentFactory(),
              "brake": rollout.ConstantAgentFactory((-0.5, 0.0))}  # fmt: skip
    args = (agents, routes, [0, 1], cfg)
    one = rollout.evaluate(*args, executor=SerialExecutor(), progress=False)
    marker = tmp_path / "killed.pid"
    ray = rollout.evaluate(*args, executor=_killing(ray_exec, marker, 0.05), progress=False)
    assert marker.exists(), "the fault was not injected"

    def strip(rows):  # wall-clock timings differ between runs; everything else must not
        return {k: [{f: v for f, v in r.items() if f != "timing_ms"} for r in recs]
                for k, recs in rows.items()}  # fmt: skip

    assert [len(v) for v in ray.values()] == [4, 4]
    assert strip(ray) == strip(one)


def test_ray_max_workers_bounds_in_flight_tasks(ray_exec):
    ns = argparse.Namespace(executor="ray", ray_address=None, max_retries=1)
    ex = EX.executor_from_args(ns, workers=1)  # joins the running instance
    assert not ex._owns_ray
    futs = [ex.submit(pow, i, 2) for i in range(3)]
    assert ex._inflight <= 1
    assert [f.result(timeout=60) for f in futs] == [0, 1, 4]
    ex.shutdown()
    assert ex.stats == {"submitted": 3, "completed": 3, "failed": 0}
    with pytest.raises(RuntimeError, match="after shutdown"):
        ex.submit(pow, 1, 2)


def test_tqdm_progress_and_completion_order(tmp_path, ray_exec):
    man = tmp_path / "m.jsonl"
    out = run_shards(functools.partial(synthetic_shard, out_dir=tmp_path), SHARDS[:2],
                        executor=ray_exec, manifest=man, order="completion")  # fmt: skip
    assert [len(r) for r in out] == [2, 2]
    assert sorted(r.clip_id for r in read_manifest(man)) == sorted(
        r.clip_id for shard in out for r in shard
    )


# ------------------------------------------------------------------------------------- DDP

DDP_SHARDS = [(s, i) for s in ("highway", "merge", "roundabout") for i in range(2)]
DDP_ARGS = {"variants": ("no_mil", "full"), "epochs": 3, "batch_size": 4}
MINILM_ID = "minilm-all-MiniLM-L6-v2"  # the training code's caption-cache id for MiniLM


@pytest.fixture(scope="module")
def ddp_data(tmp_path_factory):
    """A 12-clip synthetic manifest, a tiny frozen backbone, caption caches, a reference run."""
    from vlaad_plugin.config import ScorerConfig
    from vlaad_plugin.scorer import VLAADScorer
    from vlaad_plugin.training import TrainConfig, train_scorer
    from vlaad_plugin.training.cache import caption_cache

    root = tmp_path_factory.mktemp("ddp")
    man = root / "data" / "manifest.jsonl"
    run_shards(functools.partial(synthetic_shard, out_dir=root / "data", frames=12, size=32),
                  DDP_SHARDS, manifest=man, progress=False)  # fmt: skip
    VLAADScorer(ScorerConfig.tiny(text_encoder="minilm"), seed=0).save_pretrained(root / "bb")
    caps = [r.caption for r in read_manifest(man)]
    for name in ("c_ref", "c_one", "c_two"):
        caption_cache(caps, MINILM_ID, hashed_caption_embeddings, root / name)
    cfg = TrainConfig(epochs=DDP_ARGS["epochs"], batch_size=DDP_ARGS["batch_size"])
    train_scorer(man, root / "ref", backbone=root / "bb", variants=DDP_ARGS["variants"], n_seeds=1,
                 epochs=cfg.epochs, train_config=cfg, cache_dir=root / "c_ref", plots=False,
                 progress=False)  # fmt: skip
    return root, man, cfg


def _heads(run_dir):
    from safetensors.torch import load_file

    return {p.stem: load_file(p) for p in sorted((run_dir / "heads").glob("*.safetensors"))}


def _max_head_diff(a, b):
    assert a.keys() == b.keys() and a
    return max(float((a[h][k] - b[h][k]).abs().max()) for h in a for k in a[h])


def _embeds(cache_dir):
    from safetensors.torch import load_file

    (path,) = sorted(cache_dir.glob("embeds-*.safetensors"))
    return path.name, load_file(path)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 50), world=st.integers(1, 5))
def test_shards_partition_the_indices(n, world):
    parts = [ddp.shard_indices(n, r, world) for r in range(world)]
    assert sorted(np.concatenate(parts).tolist()) == list(range(n))
    assert max(p.size for p in parts) - min(p.size for p in parts) <= 1


def test_no_torchrun_environment_is_the_single_process_path(monkeypatch):
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    ctx = ddp.init_distributed()
    assert (ctx.distributed, ctx.rank, ctx.world_size, ctx.is_main) == (False, 0, 1, True)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="expected 0 <= RANK < WORLD_SIZE, got RANK=2"):
        ddp.init_distributed()


def test_one_process_equals_vlaad_train(ddp_data):
    root, man, cfg = ddp_data
    ddp.train_scorer_ddp(man, root / "one", backbone=root / "bb", variants=DDP_ARGS["variants"],
                         epochs=cfg.epochs, train_config=cfg, cache_dir=root / "c_one",
                         progress=False, ctx=ddp.DistContext())  # fmt: skip
    assert _max_head_diff(_heads(root / "ref"), _heads(root / "one")) < 1e-6
    assert json.loads((root / "one" / "ddp.json").read_text())["world_size"] == 1


def test_sharded_cache_merge_and_rerun_in_a_one_rank_gloo_group(ddp_data, tmp_path):
    import torch.distributed as dist

    from vlaad_plugin.scorer import VLAADScorer
    from vlaad_plugin.training.cache import load_manifest

    root, man, _ = ddp_data
    scorer = VLAADScorer.from_pretrained(root / "bb")
    loaded = load_manifest(man)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        ctx = ddp.DistContext(rank=0, world_size=1, backend="gloo")  # the sharded code path
        first = ddp.sharded_embedding_cache(scorer, loaded, tmp_path / "c", ctx)
        again = ddp.sharded_embedding_cache(scorer, loaded, tmp_path / "c", ctx)  # merged: a hit
    finally:
        dist.destroy_process_group()
    name_ref, ref = _embeds(root / "c_ref")
    assert first.path.name == again.path.name == name_ref and again.hit
    assert first.clip_ids == [r.clip_id for r in read_manifest(man)]
    assert torch_allclose(first.snippet_embeds, ref["snippet_embeds"], atol=1e-5)
    assert torch_allclose(first.clip_embeds, ref["clip_embeds"], atol=1e-5)


def test_torchrun_two_gloo_processes_match_one(ddp_data):
    root, man, cfg = ddp_data
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
        "-m", "vlaad_plugin.distributed.ddp", "--manifest", str(man), "--backbone",
        str(root / "bb"), "--out", str(root / "two"), "--cache-dir", str(root / "c_two"),
        "--variants", ",".join(DDP_ARGS["variants"]), "--epochs", str(cfg.epochs),
        "--batch-size", str(cfg.batch_size), "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((root / "two" / "ddp.json").read_text())
    assert (info["world_size"], info["backend"]) == (2, "gloo")
    # The sharded cache is the single-process cache: same key (file name), same embeddings.
    (name_ref, ref), (name_two, two) = _embeds(root / "c_ref"), _embeds(root / "c_two")
    assert name_ref == name_two
    for k in ref:
        assert torch_allclose(ref[k], two[k], atol=1e-5)
    assert (root / "c_two" / "shards-of-2").is_dir()
    # Heads: the same updates up to float rounding (amplified a little by Adam's normalisation).
    assert _max_head_diff(_heads(root / "ref"), _heads(root / "two")) < 1e-4
    m_ref = json.loads((root / "ref" / "metrics.json").read_text())
    m_two = json.loads((root / "two" / "metrics.json").read_text())
    assert m_two["n_clips"] == m_ref["n_clips"]
    assert abs(m_two["threshold"] - m_ref["threshold"]) < 1e-3


def torch_allclose(a, b, atol):
    return a.shape == b.shape and bool((a.float() - b.float()).abs().max() <= atol)


def test_all_gather_bytes_and_dist_context_without_a_process_group():
    assert ddp.all_gather_bytes(ddp.DistContext(), b"payload") == [b"payload"]
    with pytest.raises(ValueError, match=r"DistContext.rank: expected an int >= 0 and <= 1"):
        ddp.DistContext(rank=2, world_size=2)
    hooks = ddp.parallel_hooks(ddp.DistContext())
    assert hooks.is_main and hooks.provenance == {"world_size": 1}
