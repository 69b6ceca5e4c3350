"""LeRobot adapter: exact injection (ACT, Diffusion), pipelines, strict save/load, data, fine-tune."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("lerobot")
pytest.importorskip("diffusers")

from _backends import tiny_lerobot_policy  # noqa: E402
from lerobot.processor import make_default_pre_post_processors  # noqa: E402

from vlaad_plugin.adapters import lerobot as adapter  # noqa: E402
from vlaad_plugin.recipes.lerobot.data import STATE_NAMES  # noqa: E402

torch.set_num_threads(1)
N_STATE, IMG = 4, 32
TOL = 1e-5


def _tiny(kind: str, n_state: int = N_STATE):
    return tiny_lerobot_policy(kind, n_state, IMG)


STATS = {
    "observation.state": {
        "mean": np.linspace(-1, 1, N_STATE, dtype=np.float32),
        "std": np.full(N_STATE, 2.0, np.float32),
        "min": np.full(N_STATE, -3.0, np.float32),
        "max": np.full(N_STATE, 3.0, np.float32),
    },
    "action": {
        "mean": np.zeros(2, np.float32),
        "std": np.ones(2, np.float32),
        "min": -np.ones(2, np.float32),
        "max": np.ones(2, np.float32),
    },
    "observation.image": {
        "mean": np.full((3, 1, 1), 0.5, np.float32),
        "std": np.full((3, 1, 1), 0.25, np.float32),
    },
}


@pytest.fixture(scope="module")
def policies():
    out = {}
    for kind in adapter.SUPPORTED_POLICIES:
        base = _tiny(kind)
        pre, post = make_default_pre_post_processors(base.config, STATS)
        out[kind] = (base, adapter.inject_risk(base), pre, post)
    return out


def _chunk(policy, kind, image, state, noise_seed=0):
    """Action chunk from normalised inputs; the Diffusion sampler's noise is seeded."""
    if kind == "act":
        return policy.predict_action_chunk({"observation.image": image, "observation.state": state})
    reps = policy.config.n_obs_steps
    batch = {
        "observation.image": image[:, None].expand(-1, reps, -1, -1, -1),
        "observation.state": state[:, None].expand(-1, reps, -1),
    }
    gen = torch.Generator().manual_seed(noise_seed)
    noise = torch.randn(image.shape[0], policy.config.horizon, 2, generator=gen)
    torch.manual_seed(noise_seed)  # DDPM steps draw from the global RNG
    return policy.predict_action_chunk(batch, noise=noise)


class ConstToken:
    """A stand-in RiskToken: constant risk, counts calls."""

    def __init__(self, value: float):
        self.value, self.calls, self.resets = value, 0, 0

    def step(self, frames):
        self.calls += 1
        if np.ndim(frames) == 3:  # one (H, W, 3) frame -> float, like RiskToken
            return float(self.value)
        return np.full(len(frames), self.value, np.float32)

    def reset(self):
        self.resets += 1


# ------------------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("kind", ["act", "diffusion"])
@settings(max_examples=6, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    batch=st.integers(1, 3),
    risk=st.floats(0.0, 1.0, allow_nan=False),
)
def test_outputs_identical_at_init_for_any_risk(policies, kind, seed, batch, risk):
    base, patched, _, _ = policies[kind]
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(batch, 3, IMG, IMG, generator=g)
    state = torch.randn(batch, N_STATE, generator=g) * 3
    risk_col = torch.full((batch, 1), risk)
    want = _chunk(base, kind, image, state, seed)
    got = _chunk(patched, kind, image, torch.cat([state, risk_col], -1), seed)
    assert got.shape == want.shape
    assert (got - want).abs().max().item() <= TOL


@pytest.mark.parametrize("kind", ["act", "diffusion"])
@settings(max_examples=4, deadline=None)
@given(risk=st.floats(0.0, 1.0, allow_nan=False), seed=st.integers(0, 1000))
def test_pipeline_select_action_identical(policies, kind, risk, seed):
    base, patched, pre, post = policies[kind]
    token = ConstToken(risk)
    pre_r, post_r = adapter.inject_risk_processors(pre, post, state_dim=N_STATE, token=token)
    g = torch.Generator().manual_seed(seed)
    base.reset()
    patched.reset()
    for _ in range(3):  # crosses an action-queue refill (n_action_steps = 2)
        obs = {
            "observation.image": torch.rand(3, IMG, IMG, generator=g),
            "observation.state": torch.randn(N_STATE, generator=g),
        }
        torch.manual_seed(seed)
        want = post(base.select_action(pre(dict(obs))))
        torch.manual_seed(seed)
        batch = pre_r(dict(obs))
        assert batch["observation.state"].shape == (1, N_STATE + 1)
        got = post_r(patched.select_action(batch))
        assert (got - want).abs().max().item() <= TOL
    assert token.calls == 3
    pre_r.reset()
    assert token.resets == 1


def test_risk_stats_enter_both_normaliser_and_unnormaliser(policies):
    _, _, pre, post = policies["act"]
    stats = adapter.risk_stats([0.2, 0.2, 0.2])  # constant risk: std must be floored
    assert stats["std"] == adapter.MIN_RISK_STD and stats["max"] > stats["min"]
    pre_r, post_r = adapter.inject_risk_processors(pre, post, state_dim=N_STATE, stats=stats)
    norm = pre_r.steps[-1]
    assert norm.features["observation.state"].shape == (N_STATE + 1,)
    mean = np.asarray(norm.stats["observation.state"]["mean"])
    assert mean.shape == (N_STATE + 1,) and mean[-1] == pytest.approx(0.2)
    unnorm = post_r.steps[0]
    assert np.asarray(unnorm.stats["observation.state"]["std"])[-1] == pytest.approx(0.05)
    # normalised risk = (r - mean) / std: the patched pipeline applies it to the last column only
    out = pre_r({"observation.image": torch.rand(3, IMG, IMG), "observation.state": torch.tensor(
        [0.0, 0.0, 0.0, 0.0, 0.3])})  # fmt: skip
    want_old = (torch.zeros(N_STATE) - torch.from_numpy(STATS["observation.state"]["mean"])) / 2.0
    torch.testing.assert_close(out["observation.state"][0, :N_STATE], want_old)
    assert out["observation.state"][0, -1].item() == pytest.approx((0.3 - 0.2) / 0.05, rel=1e-4)
    # the originals are untouched
    assert pre.steps[-1].features["observation.state"].shape == (N_STATE,)


# ------------------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_gradients_reach_risk_parameters(policies, kind):
    _, patched, _, _ = policies[kind]
    import copy

    model = copy.deepcopy(patched).train()
    b, cfg = 2, model.config
    if kind == "act":
        batch = {
            "observation.image": torch.randn(b, 3, IMG, IMG),
            "observation.state": torch.cat([torch.randn(b, N_STATE), torch.ones(b, 1)], -1),
            "action": torch.randn(b, cfg.chunk_size, 2),
            "action_is_pad": torch.zeros(b, cfg.chunk_size, dtype=torch.bool),
        }
    else:
        s = cfg.n_obs_steps
        batch = {
            "observation.image": torch.randn(b, s, 3, IMG, IMG),
            "observation.state": torch.cat([torch.randn(b, s, N_STATE), torch.ones(b, s, 1)], -1),
            "action": torch.randn(b, cfg.horizon, 2),
            "action_is_pad": torch.zeros(b, cfg.horizon, dtype=torch.bool),
        }
    loss, _ = model.forward(batch)
    loss.backward()
    risk = adapter.risk_parameters(model)
    assert risk and all(n.rsplit(".", 1)[1] == "risk_weight" for n in risk)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in risk.values())


def test_risk_linear_fold_matches():
    base = torch.nn.Linear(3, 5)
    layer = adapter.GatheredRiskLinear(base, [1], 4)
    with torch.no_grad():
        layer.risk_weight.normal_()
    x = torch.randn(7, 4)
    torch.testing.assert_close(layer.fold()(x), layer(x))
    with pytest.raises(ValueError, match="last dim 4"):
        layer(torch.randn(2, 3))


# ------------------------------------------------------------------------------------- errors


def test_inject_errors(policies):
    _, patched, pre, post = policies["act"]
    with pytest.raises(ValueError, match="applied twice"):
        adapter.inject_risk(patched)
    with pytest.raises(
        ValueError, match=r"expected a LeRobot policy of type \['act', 'diffusion'\]"
    ):
        adapter.inject_risk(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="of width 7"):
        adapter.inject_risk_processors(pre, post, state_dim=7)
    step = adapter.RiskTokenProcessorStep(state_dim=N_STATE)
    obs = {"observation.image": torch.rand(3, IMG, IMG), "observation.state": torch.zeros(N_STATE)}
    with pytest.raises(ValueError, match="has no token"):
        step.observation(dict(obs))
    # a state that already carries the risk (dataset batches) passes through
    full = {**obs, "observation.state": torch.zeros(N_STATE + 1)}
    assert step.observation(dict(full))["observation.state"].shape == (N_STATE + 1,)
    with pytest.raises(ValueError, match=r"float frames must be in \[0, 1\]"):
        adapter.RiskTokenProcessorStep(state_dim=N_STATE, token=ConstToken(0.1)).observation(
            {**obs, "observation.image": torch.full((3, IMG, IMG), 4.0)}
        )


# ------------------------------------------------------------------------------------- save / load


def test_save_load_round_trip_strict(policies, tmp_path):
    base, patched, pre, post = policies["act"]
    model = adapter.inject_risk(base)
    with torch.no_grad():
        for p in adapter.risk_parameters(model).values():
            p.normal_()  # a fine-tuned token: must survive the round trip
    pre_r, post_r = adapter.inject_risk_processors(
        pre, post, state_dim=N_STATE, token=ConstToken(0.5)
    )
    out = adapter.save_pretrained(model, tmp_path / "pat", preprocessor=pre_r, postprocessor=post_r)
    record = json.loads((out / adapter.RISK_MARKER_FILE).read_text())
    assert record["state_dim"] == N_STATE and record["policy_type"] == "act"
    loaded = adapter.from_pretrained(out)
    sd_a, sd_b = model.state_dict(), loaded.state_dict()
    assert sd_a.keys() == sd_b.keys()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    token = ConstToken(0.5)
    pre_l, post_l = adapter.load_processors(out, token=token)
    obs = {"observation.image": torch.rand(3, IMG, IMG), "observation.state": torch.randn(N_STATE)}
    b1, b2 = pre_r(dict(obs)), pre_l(dict(obs))
    torch.testing.assert_close(b1["observation.state"], b2["observation.state"])
    assert token.calls == 1
    a1 = model.eval().predict_action_chunk(b1)
    torch.testing.assert_close(loaded.predict_action_chunk(b2), a1)
    # overwrite in place is atomic and leaves no temp dirs behind
    adapter.save_pretrained(model, out, preprocessor=pre_r, postprocessor=post_r)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pat"]


def test_original_checkpoint_loads_with_only_risk_missing(policies, tmp_path):
    from safetensors.torch import load_file, save_file

    base, _, _, _ = policies["diffusion"]
    base.save_pretrained(tmp_path / "orig")
    loaded = adapter.from_pretrained(tmp_path / "orig")
    assert adapter.risk_info(loaded)["state_dim"] == N_STATE
    assert all(p.abs().sum() == 0 for p in adapter.risk_parameters(loaded).values())
    fresh = adapter.inject_risk(base)
    missing = adapter.load_state_dict_strict(fresh, base.state_dict())
    assert missing and all(k.endswith("risk_weight") for k in missing)
    # a corrupted checkpoint (one real key missing) is an error, not a log line
    sd = load_file(str(tmp_path / "orig" / "model.safetensors"))
    sd.pop(next(k for k in sd if k.endswith("cond_encoder.1.bias")))
    save_file(sd, str(tmp_path / "orig" / "model.safetensors"))
    with pytest.raises(ValueError, match="missing"):
        adapter.from_pretrained(tmp_path / "orig")


# ------------------------------------------------------------------------------------- real token


def test_processor_step_with_real_risk_token(policies):
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    _, patched, pre, post = policies["act"]
    token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=0), frame_stride=1)
    pre_r, post_r = adapter.inject_risk_processors(pre, post, state_dim=N_STATE, token=token)
    frame = np.random.default_rng(0).integers(0, 256, (IMG, IMG, 3), dtype=np.uint8)
    obs = {"observation.image": torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0,
           "observation.state": torch.zeros(N_STATE)}  # fmt: skip
    batch = pre_r(obs)
    expected = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=0), frame_stride=1).step(frame)
    risk_norm = batch["observation.state"][0, -1].item()  # default stats: mean 0, std 1
    assert 0.0 < risk_norm < 1.0 and risk_norm == pytest.approx(expected, abs=1e-6)
    assert patched.select_action(batch).shape == (1, 2)


# ------------------------------------------------------------------------------------- data + BC


def _episodes(n_ep=2, length=10, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_ep):
        state = rng.normal(size=(length, len(STATE_NAMES))).astype(np.float32)
        out.append(
            {
                "image": rng.integers(0, 256, (length, IMG, IMG, 3), dtype=np.uint8),
                "state": state,
                "action": np.tanh(state[:, :2]).astype(np.float32),  # learnable from the state
                "risk": rng.random(length).astype(np.float32),
            }
        )
    return out


@pytest.fixture(scope="module")
def demo_dataset(tmp_path_factory):
    from vlaad_plugin.recipes.lerobot.data import write_lerobot_dataset

    root = tmp_path_factory.mktemp("demos") / "ds"
    episodes = _episodes()
    return write_lerobot_dataset(root, episodes, fps=4, with_risk=True), episodes


def test_dataset_writer_round_trip(demo_dataset):
    ds, episodes = demo_dataset
    assert ds.meta.total_episodes == 2 and len(ds) == 20
    names = ds.meta.features["observation.state"]["names"]
    assert names[-1] == "risk" and len(names) == len(STATE_NAMES) + 1
    item = ds[13]  # episode 1, frame 3
    ep, t = episodes[1], 3
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == t
    want_state = np.concatenate([ep["state"][t], ep["risk"][t : t + 1]])
    np.testing.assert_allclose(item["observation.state"].numpy(), want_state, rtol=0, atol=0)
    np.testing.assert_allclose(item["action"].numpy(), ep["action"][t], rtol=0, atol=0)
    image = (item["observation.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(image, ep["image"][t])  # PNG: lossless


def test_use_policy_stats_for_lerobot_train(tmp_path):
    """lerobot-train builds its normaliser from meta/stats.json: the policy's stats must win."""
    from lerobot.datasets.io_utils import load_stats

    from vlaad_plugin.recipes.lerobot import finetune as ft
    from vlaad_plugin.recipes.lerobot.data import use_policy_stats, write_lerobot_dataset

    ds = write_lerobot_dataset(tmp_path / "ds", _episodes(1, 4, seed=3), fps=4, with_risk=True)
    n = len(STATE_NAMES)
    base = _tiny("act", n_state=n)
    pre, post = ft.make_processors(base, ds)
    pre_r, _ = adapter.inject_risk_processors(pre, post, state_dim=n)
    # a "pretrained" normaliser that differs from the dataset's stats
    pre_r.steps[-1].stats["observation.state"]["mean"] = np.arange(n + 1, dtype=np.float32)
    use_policy_stats(ds.root, pre_r)
    stats = load_stats(ds.root)
    np.testing.assert_array_equal(stats["observation.state"]["mean"], np.arange(n + 1))
    assert stats["observation.state"]["std"][-1] == 1.0  # DEFAULT_RISK_STATS
    assert stats["action"]["count"][0] == 4  # the dataset's other stats are kept
    with pytest.raises(ValueError, match="width"):
        use_policy_stats(ds.root, pre)  # no risk column: a mismatch, not a silent write


def test_highway_expert_episode():
    from vlaad_plugin.recipes.lerobot.data import DemoConfig, collect_episodes

    (episode,) = collect_episodes(
        DemoConfig(episodes=1, max_steps=4, frame_size=IMG), token=ConstToken(0.25)
    )
    assert episode["image"].shape == (4, IMG, IMG, 3) and episode["image"].std() > 0
    assert np.all(np.abs(episode["action"]) <= 1) and episode["state"][0, 0] > 0  # moving
    np.testing.assert_array_equal(episode["risk"], np.full(4, 0.25, np.float32))
    # the project's scenario + privileged expert (vlaad_plugin.sim, policies.expert)
    (episode,) = collect_episodes(DemoConfig(scenario="highway", episodes=1, max_steps=2))
    # the ego's own state only (speed, heading, lane offset): no other actor's ground truth
    assert episode["image"].shape == (2, 64, 64, 3) and episode["state"].shape == (2, 3)
    with pytest.raises(ValueError, match="whole multiple"):
        DemoConfig(policy_frequency=5, simulation_frequency=12)


def test_finetune_moves_risk_weights_and_loss_falls(demo_dataset, tmp_path):
    from vlaad_plugin.recipes.lerobot import finetune as ft

    ds, _ = demo_dataset
    base = _tiny("act", n_state=len(STATE_NAMES))  # the dataset's STATE_NAMES
    pre, post = ft.make_processors(base, ft.open_dataset(ds, base.config))
    cfg = ft.FinetuneConfig(epochs=5, lr=1e-3, batch_size=20)  # one step per epoch: fast
    with_risk = ft.finetune(base, pre, post, ds, cfg, with_risk=True, output_dir=tmp_path / "ft")
    assert with_risk.steps == 5 and len(with_risk.epoch_losses) == 5
    assert with_risk.epoch_losses[-1] < with_risk.epoch_losses[0]
    assert all(p.abs().sum() > 0 for p in adapter.risk_parameters(with_risk.policy).values())
    assert adapter.risk_info(base) is None  # the pretrained policy is untouched
    reloaded = adapter.from_pretrained(tmp_path / "ft")
    w = "model.encoder_robot_state_input_proj.risk_weight"
    torch.testing.assert_close(reloaded.state_dict()[w], with_risk.policy.state_dict()[w])
    control = ft.finetune(base, pre, post, ds, cfg, with_risk=False)
    assert adapter.risk_info(control.policy) is None and control.steps == with_risk.steps
    with pytest.raises(ValueError, match="epochs: expected an int >= 1"):
        ft.FinetuneConfig(epochs=0)


def test_sample_every_trains_on_the_query_frames_only(demo_dataset):
    from vlaad_plugin.recipes.lerobot import finetune as ft

    ds, _ = demo_dataset  # 2 episodes x 10 frames: frames 0 and 5 of each are query frames
    base = _tiny("act", n_state=len(STATE_NAMES))
    train = ft.open_dataset(ds, base.config)
    pre, post = ft.make_processors(base, train)
    cfg = ft.FinetuneConfig(epochs=2, lr=1e-4, batch_size=1, sample_every=5)
    result = ft.train_policy(base, pre, post, train, cfg, drop_risk=True)
    assert result.steps == 2 * 4
    with pytest.raises(ValueError, match="sample_every: expected an int >= 1"):
        ft.FinetuneConfig(sample_every=0)


# ------------------------------------------------------------------------------------- observation.risk


def _feature_batch(policy, kind, image, state, risk):
    """``_chunk``'s batch with the risk as its own ``observation.risk`` feature."""
    if kind == "act":
        return {"observation.image": image, "observation.state": state, "observation.risk": risk}
    reps = policy.config.n_obs_steps
    return {
        "observation.image": image[:, None].expand(-1, reps, -1, -1, -1),
        "observation.state": state[:, None].expand(-1, reps, -1),
        "observation.risk": risk[:, None].expand(-1, reps, -1),
    }


def _chunk_of(policy, kind, batch, noise_seed):
    if kind == "act":
        return policy.predict_action_chunk(batch)
    gen = torch.Generator().manual_seed(noise_seed)
    noise = torch.randn(
        batch["observation.state"].shape[0], policy.config.horizon, 2, generator=gen
    )
    torch.manual_seed(noise_seed)
    return policy.predict_action_chunk(batch, noise=noise)


@pytest.fixture(scope="module")
def feature_policies(policies):
    return {k: adapter.inject_risk(v[0], feature="observation.risk") for k, v in policies.items()}


@pytest.mark.parametrize("kind", ["act", "diffusion"])
@settings(max_examples=6, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    batch=st.integers(1, 3),
    risk=st.floats(0.0, 1.0, allow_nan=False),
)
def test_risk_feature_outputs_identical_at_init(
    policies, feature_policies, kind, seed, batch, risk
):
    """Exact (measured 0.0) and bitwise equal to the widened-state option."""
    base, patched_state, _, _ = policies[kind]
    patched = feature_policies[kind]
    for p in (base, patched_state, patched):
        p.reset()  # offline mode: empty Diffusion observation queues (other tests fill them)
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(batch, 3, IMG, IMG, generator=g)
    state = torch.randn(batch, N_STATE, generator=g) * 3
    risk_col = torch.full((batch, 1), risk)
    want = _chunk(base, kind, image, state, seed)
    got = _chunk_of(patched, kind, _feature_batch(patched, kind, image, state, risk_col), seed)
    assert (got - want).abs().max().item() == 0.0
    assert torch.equal(
        got, _chunk(patched_state, kind, image, torch.cat([state, risk_col], -1), seed)
    )


def test_risk_feature_config_and_record(policies, feature_policies):
    base = policies["act"][0]
    patched = feature_policies["act"]
    feats = patched.config.input_features
    assert tuple(feats["observation.state"].shape) == (N_STATE,)
    assert tuple(feats["observation.risk"].shape) == (1,)
    assert feats["observation.risk"].type.name == "STATE"  # as dataset_to_policy_features says
    assert adapter.risk_info(patched)["feature"] == "observation.risk"
    assert "observation.risk" not in base.config.input_features  # the original is untouched
    assert isinstance(patched, type(base)) and adapter.is_risk_injected(patched)
    with pytest.raises(ValueError, match="feature: expected one of"):
        adapter.inject_risk(base, feature="observation.environment_state")
    with pytest.raises(ValueError, match=r"expected batch\['observation.risk'\]"):
        patched.predict_action_chunk(
            {
                "observation.image": torch.rand(1, 3, IMG, IMG),
                "observation.state": torch.zeros(1, 4),
            }
        )


@pytest.mark.parametrize("kind", ["act", "diffusion"])
@settings(max_examples=3, deadline=None)
@given(risk=st.floats(0.0, 1.0, allow_nan=False), seed=st.integers(0, 1000))
def test_risk_feature_pipeline_select_action_identical(
    policies, feature_policies, kind, risk, seed
):
    base, _, pre, post = policies[kind]
    patched = feature_policies[kind]
    stats = adapter.risk_stats([0.1, 0.4, 0.9])
    pre_r, post_r = adapter.inject_risk_processors(
        pre,
        post,
        state_dim=N_STATE,
        stats=stats,
        token=ConstToken(risk),
        feature="observation.risk",
    )
    pre_s, _ = adapter.inject_risk_processors(
        pre, post, state_dim=N_STATE, stats=stats, token=ConstToken(risk)
    )
    norm = pre_r.steps[-1]
    assert norm.features["observation.state"].shape == (N_STATE,)
    assert norm.features["observation.risk"].shape == (1,)
    assert np.asarray(norm.stats["observation.risk"]["std"]).shape == (1,)
    g = torch.Generator().manual_seed(seed)
    base.reset()
    patched.reset()
    for _ in range(3):  # crosses an action-queue refill (n_action_steps = 2)
        obs = {
            "observation.image": torch.rand(3, IMG, IMG, generator=g),
            "observation.state": torch.randn(N_STATE, generator=g),
        }
        torch.manual_seed(seed)
        want = post(base.select_action(pre(dict(obs))))
        torch.manual_seed(seed)
        batch = pre_r(dict(obs))
        assert batch["observation.state"].shape == (1, N_STATE)
        assert batch["observation.risk"].shape == (1, 1)
        widened = pre_s(dict(obs))["observation.state"]  # same stats, the default option
        assert torch.equal(batch["observation.risk"][:, 0], widened[:, -1])
        got = post_r(patched.select_action(batch))
        assert torch.equal(got, want)


def test_risk_feature_gradients_and_save_load(policies, feature_policies, tmp_path):
    import copy

    _, _, pre, post = policies["act"]
    model = copy.deepcopy(feature_policies["act"]).train()
    cfg = model.config
    batch = {
        "observation.image": torch.randn(2, 3, IMG, IMG),
        "observation.state": torch.randn(2, N_STATE),
        "observation.risk": torch.ones(2, 1),
        "action": torch.randn(2, cfg.chunk_size, 2),
        "action_is_pad": torch.zeros(2, cfg.chunk_size, dtype=torch.bool),
    }
    model.forward(batch)[0].backward()
    risk = adapter.risk_parameters(model)
    assert risk and all(p.grad is not None and p.grad.abs().sum() > 0 for p in risk.values())
    with torch.no_grad():
        for p in risk.values():
            p.normal_()
    model.eval()
    pre_r, post_r = adapter.inject_risk_processors(
        pre, post, state_dim=N_STATE, token=ConstToken(0.3), feature="observation.risk"
    )
    out = adapter.save_pretrained(model, tmp_path / "f", preprocessor=pre_r, postprocessor=post_r)
    loaded = adapter.from_pretrained(out)
    assert (
        type(loaded) is type(model) and adapter.risk_info(loaded)["feature"] == "observation.risk"
    )
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in model.state_dict().items())
    pre_l, _ = adapter.load_processors(out, token=ConstToken(0.3))
    obs = {"observation.image": torch.rand(3, IMG, IMG), "observation.state": torch.randn(N_STATE)}
    b1, b2 = pre_r(dict(obs)), pre_l(dict(obs))
    assert torch.equal(b1["observation.risk"], b2["observation.risk"])
    assert torch.equal(model.predict_action_chunk(b1), loaded.predict_action_chunk(b2))
    with pytest.raises(ValueError, match="says feature 'observation.risk'"):
        adapter.from_pretrained(out, feature="observation.state")
