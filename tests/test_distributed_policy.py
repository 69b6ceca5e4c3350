"""TF++-style behaviour cloning under torchrun/DDP (gloo, CPU) vs one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from vlaad_plugin.adapters import tfpp as tfpp_adapter
from vlaad_plugin.distributed import ddp
from vlaad_plugin.distributed import ddp_policy as DP
from vlaad_plugin.policies import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset
from vlaad_plugin.recipes.tfpp.training import BCConfig, finetune, pretrain

torch.set_num_threads(1)
# dropout 0: the DDP run is then equal to one process up to float rounding (see ddp_policy).
CFG = TFPPConfig.tiny(dropout=0.0)
TRAIN = BCConfig(batch_size=8, seed=0)
EPOCHS = 2


def _synthetic(n_episodes: int = 3, length: int = 9, seed: int = 0) -> DrivingDataset:
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    speed = rng.uniform(0, 10, n).astype(np.float32)
    command = rng.integers(0, 4, n)
    steps = np.arange(1, CFG.num_waypoints + 1, dtype=np.float32) * 0.5
    waypoints = np.stack([speed[:, None] * steps, (command[:, None] - 1.5) * steps], axis=-1)
    return DrivingDataset(
        {
            "frames": rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
            "speed": speed,
            "command": command,
            "waypoints": waypoints,  # (N, W, 2)
            "target_speed": rng.uniform(0, 9, n),
            "episode": np.repeat(np.arange(n_episodes), length),
            "tick": np.tile(np.arange(length) * 5, n_episodes),
        },
        {"collect": {"store_every": 5}},
    )


def _max_diff(a: torch.nn.Module, b: torch.nn.Module) -> float:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and sa
    return max(float((sa[k].double() - sb[k].double()).abs().max()) for k in sa)


@pytest.fixture(scope="module")
def data_and_ref(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp_policy")
    data = _synthetic()
    data.save(root / "demos.safetensors")
    ref, result = pretrain(data, CFG, epochs=EPOCHS, config=TRAIN, seed=0, log=None)
    ref.save_pretrained(root / "pre")
    return root, data, ref, result


def test_row_sharded_hooks_in_a_one_rank_gloo_group_equal_train_bc(data_and_ref, tmp_path):
    """The DDP code path (sync BN, global-batch loss, DDP wrapper) with W = 1 vs plain train_bc."""
    import torch.distributed as dist

    _, data, ref, ref_result = data_and_ref
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        hooks = DP.RowShardedDDP(ddp.DistContext(rank=0, world_size=1, backend="gloo"))
        pol, result = pretrain(data, CFG, epochs=EPOCHS, config=TRAIN, seed=0, log=None,
                               parallel=hooks)  # fmt: skip
    finally:
        dist.destroy_process_group()
    assert _max_diff(ref, pol) < 1e-5
    assert result.steps == ref_result.steps == EPOCHS * 4
    assert abs(result.history[-1]["loss"] - ref_result.history[-1]["loss"]) < 1e-5
    # the plain BatchNorm layers are back, sharing the trained weights
    assert not any(isinstance(m, DP.SyncBatchNorm2dCPU) for m in pol.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in pol.modules()) == 3


def test_one_process_entry_point_is_pretrain_and_finetune(data_and_ref, tmp_path, monkeypatch):
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    root, data, ref, _ = data_and_ref
    pol, _ = DP.train_policy_ddp(DP.load_dataset(root), tmp_path / "pre", policy_config=CFG,
                                 epochs=EPOCHS, config=TRAIN, log=None)  # fmt: skip
    assert _max_diff(ref, pol) == 0.0  # bitwise: no process group, plain train_bc
    loaded = TFPPStylePolicy.from_pretrained(tmp_path / "pre")
    assert _max_diff(ref, loaded) == 0.0
    info = json.loads((tmp_path / "pre" / "ddp_policy.json").read_text())
    assert (info["world_size"], info["steps"]) == (1, EPOCHS * 4)
    # fine-tune 1 epoch with the risk token, against recipes.tfpp.training.finetune with the same token
    VLAADScorer(ScorerConfig.tiny(), seed=0).save_pretrained(tmp_path / "scorer")
    ft, res = DP.train_policy_ddp(data, tmp_path / "ft", mode="finetune", policy_dir=tmp_path / "pre",
                                  token_run=tmp_path / "scorer", epochs=1, log=None)  # fmt: skip
    token = RiskToken.from_pretrained(tmp_path / "scorer", frame_stride=1)
    torch.manual_seed(0)  # as train_policy_ddp(seed=0) does before the risk branch's init
    ft_ref, _ = finetune(loaded, data, epochs=1, token=token, log=None)
    assert _max_diff(ft_ref, ft) == 0.0 and res.steps == 4
    assert tfpp_adapter.from_pretrained(tmp_path / "ft").metadata["finetune"]["with_risk"]


def test_bad_inputs_are_explained(data_and_ref, tmp_path):
    _, data, _, _ = data_and_ref
    with pytest.raises(ValueError, match="mode: expected 'pretrain' or 'finetune'"):
        DP.train_policy_ddp(data, tmp_path, mode="dagger", ctx=ddp.DistContext())
    with pytest.raises(ValueError, match="expected --policy"):
        DP.train_policy_ddp(data, tmp_path, mode="finetune", ctx=ddp.DistContext())
    with pytest.raises(ValueError, match="expected a distributed DistContext"):
        DP.RowShardedDDP(ddp.DistContext())
    with pytest.raises(FileNotFoundError, match="expected a DrivingDataset"):
        DP.load_dataset(tmp_path / "missing.safetensors")
    hooks = DP.RowShardedDDP.__new__(DP.RowShardedDDP)
    hooks.ctx = ddp.DistContext(rank=1, world_size=3, backend="gloo")
    assert hooks.rows(np.arange(10, 17)).tolist() == [11, 14]
    with pytest.raises(ValueError, match="a global batch of 2 rows cannot feed 3 ranks"):
        hooks.rows(np.arange(2))


def _torchrun(*args: str) -> None:
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
        "-m", "vlaad_plugin.distributed.ddp_policy", *args,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_torchrun_two_gloo_processes_match_one(data_and_ref):
    root, _, ref, ref_result = data_and_ref
    _torchrun("--data", str(root / "demos.safetensors"), "--out", str(root / "two"), "--preset",
              "tiny", "--dropout", "0", "--epochs", str(EPOCHS), "--batch-size",
              str(TRAIN.batch_size), "--seed", "0")  # fmt: skip
    two = TFPPStylePolicy.from_pretrained(root / "two")
    assert two.config == CFG
    # Same updates up to float rounding (AdamW's normalisation amplifies it a little).
    assert _max_diff(ref, two) < 1e-4
    info = json.loads((root / "two" / "ddp_policy.json").read_text())
    assert (info["world_size"], info["backend"], info["steps"]) == (2, "gloo", EPOCHS * 4)
    for got, want in zip(info["history"], ref_result.history, strict=True):
        assert abs(got["loss"] - want["loss"]) < 1e-4


def test_torchrun_finetune_with_risk_token_matches_one_process(data_and_ref, tmp_path):
    """Risk-injected policy, episodes' risk sharded across the ranks, 5-epoch default recipe."""
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    root, data, ref, _ = data_and_ref
    VLAADScorer(ScorerConfig.tiny(), seed=0).save_pretrained(tmp_path / "scorer")
    _torchrun("--mode", "finetune", "--policy", str(root / "pre"), "--token-run",
              str(tmp_path / "scorer"), "--data", str(root / "demos.safetensors"),
              "--out", str(tmp_path / "ft"))  # fmt: skip
    two = tfpp_adapter.from_pretrained(tmp_path / "ft")
    torch.manual_seed(0)  # what train_policy_ddp(seed=0) does before the risk branch's init
    token = RiskToken.from_pretrained(tmp_path / "scorer", frame_stride=1)
    one, result = finetune(ref, data, epochs=5, lr=1e-4, token=token, log=None)
    assert result.steps == 5 * 4 and two.metadata["finetune"]["steps"] == 5 * 4
    assert two.metadata["ddp"] == {"world_size": 2, "backend": "gloo"}
    assert _max_diff(one, two) < 1e-4
