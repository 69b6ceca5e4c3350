"""The issue-15 levers, each a named option off by default: the logit as the risk input and a
learning-rate scale for the ``risk_*`` parameters (TF++ recipe)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaad_plugin.adapters.tfpp import from_pretrained, inject_risk, risk_parameters
from vlaad_plugin.pipeline import PRESETS
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.base import check_paper_levers
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset
from vlaad_plugin.recipes.tfpp.training import BCConfig, train_bc

CFG = TFPPConfig.tiny()


def _inputs(b: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (b, 32, 32, 3), generator=g, dtype=torch.uint8)
    return image, torch.rand(b, generator=g) * 10, torch.randint(0, 4, (b,), generator=g)


def test_logit_input_is_exact_at_init_and_reads_the_logit(tmp_path):
    policy = TFPPStylePolicy(CFG, seed=0).eval()
    patched = inject_risk(policy, risk_input="logit").eval()
    image, speed, command = _inputs()
    risk = torch.tensor([0.0, 0.3, 1.0])
    with torch.no_grad():
        ref = policy(image, speed, command).waypoints
        out = patched(image, speed, command, risk=risk).waypoints
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)  # the split token: fp32 rounding
        torch.nn.init.normal_(patched.risk_encoder[2].weight)
        moved = patched(image, speed, command, risk=risk).waypoints
        prob = inject_risk(policy, risk_input="probability").eval()
        prob.risk_encoder.load_state_dict(patched.risk_encoder.state_dict())
        assert not torch.allclose(prob(image, speed, command, risk=risk).waypoints, moved)
    patched.save_pretrained(tmp_path / "ckpt")
    again = from_pretrained(tmp_path / "ckpt")
    assert again.risk_injection_settings["risk_input"] == "logit"
    with torch.no_grad():
        assert torch.equal(again(image, speed, command, risk=risk).waypoints, moved)
    with pytest.raises(ValueError, match="risk_input"):
        inject_risk(policy, risk_input="odds")


def _data(n: int = 12, seed: int = 0) -> DrivingDataset:
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 10, n).astype(np.float32)
    steps = np.arange(1, CFG.num_waypoints + 1, dtype=np.float32)
    return DrivingDataset(
        {
            "frames": rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
            "speed": speed,
            "command": rng.integers(0, 4, n),
            "waypoints": np.stack([speed[:, None] * steps, 0 * steps + np.zeros((n, 1))], -1),
            "target_speed": rng.uniform(0, 9, n),
            "episode": np.repeat(np.arange(3), n // 3),
            "tick": np.tile(np.arange(n // 3) * 5, 3),
        }
    )


def _one_step(scale: float):
    policy = inject_risk(TFPPStylePolicy(CFG, seed=0))
    before = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    config = BCConfig(batch_size=12, risk_lr_scale=scale, grad_clip=0.0)
    data = _data()
    risk = np.linspace(0, 1, len(data)).astype(np.float32)
    train_bc(policy, data, epochs=1, config=config, risk=risk, log=None)
    return before, policy


def test_risk_lr_scale_scales_only_the_risk_parameters():
    before, one = _one_step(1.0)
    _, ten = _one_step(10.0)
    risk_keys = set(risk_parameters(one))
    s1, s10 = one.state_dict(), ten.state_dict()
    for k in s1:
        if k in risk_keys:
            d1, d10 = (s1[k] - before[k]).abs().max(), (s10[k] - before[k]).abs().max()
            if d1 > 0:  # Adam's first step is ~lr per weight: 10x the lr, ~10x the move
                assert 5.0 < float(d10 / d1) < 15.0, k
        else:
            assert torch.equal(s1[k], s10[k]), k  # same lr, same gradients on step 1
    assert BCConfig().risk_lr_scale == 1.0
    with pytest.raises(ValueError, match="risk_lr_scale"):
        BCConfig(risk_lr_scale=0.0)


def test_levers_are_named_preset_options_refused_where_not_implemented():
    smoke = PRESETS["smoke"]
    assert (smoke.risk_lr_scale, smoke.risk_input) == (1.0, "probability")
    lever = smoke.replace(risk_lr_scale=10.0, risk_input="logit")
    check_paper_levers(smoke, "sb3")
    with pytest.raises(ValueError, match="risk_lr_scale=10.0, risk_input='logit'"):
        check_paper_levers(lever, "sb3")
    with pytest.raises(ValueError, match="risk_input"):
        smoke.replace(risk_input="odds")
