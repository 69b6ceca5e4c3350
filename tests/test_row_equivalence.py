"""Rows that differ only by the token: each stack's fine-tune, run with a token that carries no
information (a constant risk, the zero-initialised risk weights kept frozen), trains exactly as
the w/o-token control — the same per-step losses and the same shared weights over all 5 epochs,
to float rounding (<= 1e-6). Anything else that differed between rows (data order, dropout
masks, the risk layers' draws from the global RNG) would show up here.

TF++ caveat: the attention *key* biases have zero gradient in exact arithmetic (softmax is shift
invariant), so their gradients are pure rounding noise, which AdamW turns into lr-sized steps of
either sign; they are compared separately, as having moved by no more than lr x steps.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

STEPS_TOL = 1e-6
EPOCHS = 5


def _assert_same_training(losses_a, losses_b, state_a, state_b, skip=()):
    assert len(losses_a) == len(losses_b) > EPOCHS
    np.testing.assert_allclose(losses_a, losses_b, rtol=0, atol=STEPS_TOL)
    shared = [k for k in state_a if k in state_b]
    assert len(shared) == len(state_a)  # the token row has every weight of the control
    for key in shared:
        a, b = state_a[key].double(), state_b[key].double()
        if key in skip:
            a, b = skip[key](a), skip[key](b)
        diff = float((a - b).abs().max()) if a.numel() else 0.0
        assert diff <= STEPS_TOL, f"{key}: max |diff| {diff:.3g}"


# --------------------------------------------------------------------------------------- TF++
def _driving_data(n: int = 40, size: int = 32):
    from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset

    rng = np.random.default_rng(0)
    return DrivingDataset(
        {
            "frames": rng.integers(0, 255, (n, size, size, 3)),
            "speed": rng.uniform(0, 20, n),
            "command": rng.integers(0, 4, n),
            "waypoints": rng.normal(size=(n, 4, 2)).cumsum(1),
            "target_speed": rng.uniform(0, 10, n),
            "episode": np.repeat(np.arange(4), n // 4),
            "tick": np.tile(np.arange(n // 4), 4),
            "target_point": rng.normal(size=(n, 2)) * 10,
        }
    )


def test_tfpp_token_row_without_information_trains_as_the_control():
    from vlaad_plugin.adapters.tfpp import inject_risk, risk_parameters
    from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
    from vlaad_plugin.recipes.tfpp.training import BCConfig, finetune

    data = _driving_data()
    pretrained = TFPPStylePolicy(TFPPConfig.tiny(use_target_point=True), seed=0)
    config = BCConfig(batch_size=8)
    losses = {"control": [], "token": []}
    control, rc = finetune(
        pretrained, data, EPOCHS, 1e-4, config=config, log=None, on_step=losses["control"].append
    )
    patched = inject_risk(pretrained)
    for p in risk_parameters(patched).values():
        p.requires_grad_(False)
    token, rt = finetune(
        patched,
        data,
        EPOCHS,
        1e-4,
        risk=np.full(len(data), 0.3, np.float32),
        config=config,
        log=None,
        on_step=losses["token"].append,
    )
    d = pretrained.config.d_model
    key_bias = {
        k: (lambda t: torch.cat([t[:d], t[2 * d :]]))
        for k in control.state_dict()
        if k.endswith("in_proj_bias")
    }
    state_c, state_t = control.state_dict(), token.state_dict()
    _assert_same_training(losses["control"], losses["token"], state_c, state_t, key_bias)
    bound = 1e-4 * rc.steps * 1.01  # AdamW moves a parameter by at most ~lr per step
    start = pretrained.state_dict()
    for k in key_bias:
        for state in (state_c, state_t):
            assert float((state[k][d : 2 * d] - start[k][d : 2 * d]).abs().max()) <= bound
    last = [p for n, p in risk_parameters(token).items() if n.startswith("risk_encoder.2.")]
    assert last and all(float(p.abs().max()) == 0.0 for p in last)  # frozen at zero


def test_tfpp_risk_layers_draw_from_their_own_generator():
    from vlaad_plugin.adapters.tfpp import inject_risk, risk_parameters
    from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy

    policy = TFPPStylePolicy(TFPPConfig.tiny(), seed=0)
    torch.manual_seed(1)
    before = torch.get_rng_state()
    a = risk_parameters(inject_risk(policy))
    assert torch.equal(torch.get_rng_state(), before)  # the global stream is not shifted
    torch.manual_seed(2)
    b = risk_parameters(inject_risk(policy))
    assert all(torch.equal(a[k], b[k]) for k in a)  # nor does it decide the risk layers


# ---------------------------------------------------------------------------------------- SB3
def test_sb3_token_row_without_information_trains_as_the_control():
    pytest.importorskip("stable_baselines3")
    from vlaad_plugin.adapters.sb3 import copy_model, inject_risk, risk_parameters
    from vlaad_plugin.recipes.sb3.finetune import behaviour_clone
    from vlaad_plugin.recipes.sb3.stages import new_sb3_model, sb3_env

    env = sb3_env("highway/v0", 32, 5.0)
    pretrained = new_sb3_model(env, 0)
    env.close()
    rng = np.random.default_rng(0)
    n = 100
    obs = rng.normal(size=(n, *pretrained.observation_space.shape)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    losses = {"control": [], "token": []}
    control = copy_model(pretrained)
    behaviour_clone(
        control,
        {"obs": obs, "actions": actions},
        epochs=EPOCHS,
        learning_rate=1e-4,
        seed=0,
        on_step=losses["control"].append,
    )
    token = inject_risk(pretrained)
    for p in risk_parameters(token.policy).values():
        p.requires_grad_(False)
    behaviour_clone(
        token,
        {"obs": {"obs": obs, "risk": np.full((n, 1), 0.3, np.float32)}, "actions": actions},
        epochs=EPOCHS,
        learning_rate=1e-4,
        seed=0,
        on_step=losses["token"].append,
    )
    _assert_same_training(
        losses["control"], losses["token"], control.policy.state_dict(), token.policy.state_dict()
    )


# ------------------------------------------------------------------------------------ LeRobot
def test_lerobot_token_row_without_information_trains_as_the_control(tmp_path):
    pytest.importorskip("lerobot")
    from lerobot.policies.act.modeling_act import ACTPolicy

    from vlaad_plugin.adapters import lerobot as adapter
    from vlaad_plugin.recipes.lerobot import finetune as ft
    from vlaad_plugin.recipes.lerobot.agent import STATE_NAMES, act_config
    from vlaad_plugin.recipes.lerobot.data import write_lerobot_dataset

    rng = np.random.default_rng(0)
    episodes = [
        {
            "image": rng.integers(0, 255, (12, 32, 32, 3), dtype=np.uint8),
            "state": rng.normal(size=(12, len(STATE_NAMES))).astype(np.float32),
            "action": rng.uniform(-1, 1, (12, 2)).astype(np.float32),
            "risk": np.full(12, 0.3, np.float32),
        }
        for _ in range(3)
    ]
    ds = write_lerobot_dataset(
        tmp_path / "ds", episodes, fps=20, with_risk=True, state_names=STATE_NAMES
    )
    torch.manual_seed(0)
    pretrained = ACTPolicy(act_config(32, tiny=True))
    pre, post = ft.make_processors(pretrained, ds)
    cfg = ft.FinetuneConfig(epochs=EPOCHS, batch_size=4)
    losses = {"control": [], "token": []}
    trained = {}
    for row, with_risk in (("control", False), ("token", True)):
        inputs = ft.prepare_row(copy.deepcopy(pretrained), pre, post, ds, with_risk=with_risk)
        if with_risk:
            for p in adapter.risk_parameters(inputs.policy).values():
                p.requires_grad_(False)
        result = ft.train_policy(
            inputs.policy,
            inputs.preprocessor,
            inputs.postprocessor,
            inputs.dataset,
            cfg,
            drop_risk=inputs.drop_risk,
            on_step=losses[row].append,
        )
        trained[row] = result.policy.state_dict()
    _assert_same_training(losses["control"], losses["token"], trained["control"], trained["token"])
