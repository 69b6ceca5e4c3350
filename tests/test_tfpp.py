"""TF++-style policy and its exact risk-token adapter."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from vlaad_plugin.adapters import tfpp as adapter
from vlaad_plugin.adapters.tfpp import LOG_HALF, inject_risk, is_risk_injected
from vlaad_plugin.policies import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.policies.tfpp import load_state_dict_allowing_risk, sine_position_encoding

torch.set_num_threads(1)
TOL = 1e-5


def _inputs(cfg: TFPPConfig, batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), generator=g).to(
        torch.uint8
    )
    speed = torch.rand(batch, generator=g) * 35.0
    command = torch.randint(0, cfg.num_commands, (batch,), generator=g)
    tp = torch.randn(batch, 2, generator=g) * 20 if cfg.use_target_point else None
    return image, speed, command, tp


@pytest.fixture(scope="module")
def pair():
    cfg = TFPPConfig.tiny()
    base = TFPPStylePolicy(cfg, seed=0).eval()
    return base, inject_risk(base).eval()


@pytest.fixture(scope="module")
def pair_tp():
    cfg = TFPPConfig.tiny(use_target_point=True, num_layers=3)
    base = TFPPStylePolicy(cfg, seed=1).eval()
    return base, inject_risk(base).eval()


# ---- config ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"d_model": 30}, "d_model must be a multiple of 4 \\(2-D sine encoding\\), got 30"),
        ({"d_model": 36, "num_heads": 8}, "num_heads must divide d_model = 36, got 8"),
        ({"image_size": 30}, "image_size must be a multiple of 2\\*\\*len"),
        ({"dropout": 1.0}, "dropout must be in \\[0, 1\\), got 1.0"),
        ({"speed_classes": (5.0, 1.0)}, "strictly increasing"),
        ({"speed_class_weights": (1.0,)}, "one weight per speed class"),
        ({"speed_std": 0.0}, "speed_std: expected a number > 0.0, got 0.0"),
        ({"num_layers": 0}, "num_layers: expected an int >= 1, got 0"),
    ],
)
def test_config_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        TFPPConfig.tiny(**overrides)


def test_config_roundtrip_and_unknown_keys():
    cfg = TFPPConfig.tiny()
    assert TFPPConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown keys \\['d_modle'\\]"):
        TFPPConfig.from_dict({**cfg.to_dict(), "d_modle": 3})
    default = TFPPConfig.default()
    assert default.image_size == 128 and default.token_grid == 8


def test_sine_encoding_distinct_positions():
    pe = sine_position_encoding(4, 4, 16)
    assert pe.shape == (16, 16)
    dists = torch.cdist(pe, pe) + torch.eye(16) * 10
    assert float(dists.min()) > 1e-3


# ---- policy ---------------------------------------------------------------------------------------
def test_forward_shapes_and_target_speed(pair):
    base, _ = pair
    cfg = base.config
    out = base(*_inputs(cfg, 3, 0)[:3])
    assert out.waypoints.shape == (3, cfg.num_waypoints, 2)
    assert out.speed_logits.shape == (3, len(cfg.speed_classes))
    ts = base.target_speed(out.speed_logits)
    assert ts.shape == (3,) and bool((ts >= 0).all()) and bool((ts <= max(cfg.speed_classes)).all())
    cls = base.speed_to_class(torch.tensor([0.1, 14.0, 99.0]))
    assert cls.tolist() == [0, 2, len(cfg.speed_classes) - 1]


def test_input_errors(pair):
    base, _ = pair
    cfg = base.config
    image, speed, command, _ = _inputs(cfg, 2, 0)
    with pytest.raises(TypeError, match="already normalised"):
        base(image.float() / 255, speed, command)
    with pytest.raises(ValueError, match="channels-first"):
        base(image.permute(0, 3, 1, 2), speed, command)
    with pytest.raises(ValueError, match="command must be in \\[0, 4\\)"):
        base(image, speed, torch.tensor([0, 4]))
    with pytest.raises(ValueError, match="use_target_point is False"):
        base(image, speed, command, torch.zeros(2, 2))


# ---- exactness at init ----------------------------------------------------------------------------
@settings(max_examples=12, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    batch=st.integers(1, 4),
    risks=st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=4, max_size=4),
)
def test_inject_exact_at_init(pair, seed, batch, risks):
    base, patched = pair
    image, speed, command, _ = _inputs(base.config, batch, seed)
    with torch.no_grad():
        ref = base(image, speed, command)
        out = patched(image, speed, command, risk=torch.tensor(risks[:batch]))
    assert float((ref.waypoints - out.waypoints).abs().max()) <= TOL
    assert float((ref.speed_logits - out.speed_logits).abs().max()) <= TOL


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**16), risk=st.floats(0.0, 1.0, allow_nan=False))
def test_inject_exact_with_target_point(pair_tp, seed, risk):
    base, patched = pair_tp
    image, speed, command, tp = _inputs(base.config, 2, seed)
    with torch.no_grad():
        ref = base(image, speed, command, tp)
        out = patched(image, speed, command, tp, risk=risk)  # a scalar broadcasts
    assert float((ref.waypoints - out.waypoints).abs().max()) <= TOL
    assert float((ref.speed_logits - out.speed_logits).abs().max()) <= TOL


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**16), risk=st.floats(0.0, 1.0, allow_nan=False))
def test_inject_exact_default_preset(seed, risk):
    base = TFPPStylePolicy(TFPPConfig.default(), seed=seed % 7).eval()
    patched = inject_risk(base).eval()
    image, speed, command, _ = _inputs(base.config, 2, seed)
    with torch.no_grad():
        ref = base(image, speed, command)
        out = patched(image, speed, command, risk=torch.tensor([risk, 1.0 - risk]))
    assert float((ref.waypoints - out.waypoints).abs().max()) <= TOL
    assert float((ref.speed_logits - out.speed_logits).abs().max()) <= TOL


def test_naive_zero_token_is_not_exact(pair):
    """The trap the split scheme avoids: an appended zero token changes every softmax."""
    base, _ = pair
    image, speed, command, _ = _inputs(base.config, 2, 3)
    with torch.no_grad():
        memory = torch.cat([base.encode_image(image), base.encode_state(speed, command)], 1)
        queries = base.queries.expand(2, -1, -1)
        ref = base.decoder(queries, memory)
        zero = torch.zeros_like(memory[:, :1])
        naive = base.decoder(queries, torch.cat([memory, zero], 1))
        # The same split done by hand: duplicated state token + the -ln 2 columns.
        split = torch.cat([memory, memory[:, -1:]], 1)
        n = split.shape[1]
        mask = torch.zeros(queries.shape[1], n)
        mask[:, n - 2 :] = LOG_HALF
        exact = base.decoder(queries, split, memory_mask=mask)
    assert float((naive - ref).abs().max()) > 1e-4
    assert float((exact - ref).abs().max()) <= TOL


def test_patched_class_and_risk_errors(pair):
    base, patched = pair
    assert is_risk_injected(patched) and not is_risk_injected(base)
    assert isinstance(patched, TFPPStylePolicy)
    image, speed, command, _ = _inputs(base.config, 2, 0)
    with pytest.raises(TypeError, match="call it with risk="):
        patched(image, speed, command)
    with pytest.raises(ValueError, match="a logit\\? apply a sigmoid"):
        patched(image, speed, command, risk=torch.tensor([0.5, 2.0]))
    with pytest.raises(ValueError, match="one value per sample"):
        patched(image, speed, command, risk=torch.tensor([0.1, 0.2, 0.3]))
    with pytest.raises(ValueError, match="applied twice"):
        inject_risk(patched)
    with pytest.raises(RuntimeError, match="outside its policy's forward"):
        patched.decoder(torch.zeros(1, 2, 32), torch.zeros(1, 3, 32))
    new = [n for n, _ in patched.named_parameters() if n not in dict(base.named_parameters())]
    assert new and all(n.startswith("risk_") for n in new)


def test_gradients_reach_risk_params(pair):
    _, patched = pair
    patched.train()
    try:
        cfg = patched.config
        image, speed, command, _ = _inputs(cfg, 4, 1)
        out = patched(image, speed, command, risk=torch.rand(4))
        target = torch.randn(4, cfg.num_waypoints, 2)
        loss, parts = patched.loss(out, target, torch.randint(0, len(cfg.speed_classes), (4,)))
        patched.zero_grad()
        loss.backward()
        grad = patched.risk_encoder[2].weight.grad
        assert grad is not None and float(grad.abs().sum()) > 0
        assert set(parts) == {"loss", "l1", "ce"}
    finally:
        patched.zero_grad()
        patched.eval()


# ---- a module that follows the same decoder pattern ---------------------------------------------
class _SeqFirstDriver(nn.Module):
    """Not a TFPPStylePolicy: state token first, sequence-first decoder, a key padding mask."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(5)
        self.state = nn.Linear(3, 16)
        self.tokens = nn.Linear(4, 16)
        layer = nn.TransformerDecoderLayer(16, 2, 32, dropout=0.1, batch_first=False)
        self.head = nn.ModuleDict({"dec": nn.TransformerDecoder(layer, 2)})
        self.query = nn.Parameter(torch.randn(3, 1, 16))
        self.out = nn.Linear(16, 2)

    def forward(self, x, s, pad):
        memory = torch.cat([self.state(s)[None], self.tokens(x).transpose(0, 1)], 0)  # (S, B, D)
        kpm = torch.cat([torch.zeros(x.shape[0], 1, dtype=torch.bool), pad], 1)  # (B, S)
        q = self.query.expand(-1, x.shape[0], -1)
        return self.out(self.head["dec"](q, memory, memory_key_padding_mask=kpm))  # (T, B, 2)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**16), risk=st.floats(0.0, 1.0, allow_nan=False))
def test_inject_generic_decoder_pattern(seed, risk):
    model = _SeqFirstDriver().eval()
    patched = inject_risk(model, decoder_attr="head.dec", state_index=0, hidden=8).eval()
    g = torch.Generator().manual_seed(seed)
    x, s = torch.randn(2, 5, 4, generator=g), torch.randn(2, 3, generator=g)
    pad = torch.zeros(2, 5, dtype=torch.bool)
    pad[1, 3:] = True
    with torch.no_grad():
        diff = (model(x, s, pad) - patched(x, s, pad, risk=torch.full((2,), risk))).abs().max()
    assert float(diff) <= TOL
    assert patched.risk_injection_settings["batch_first"] is False


def test_inject_errors():
    with pytest.raises(ValueError, match="has no decoder at 'decodr'"):
        inject_risk(TFPPStylePolicy(TFPPConfig.tiny()), decoder_attr="decodr")
    with pytest.raises(TypeError, match="no memory_mask argument"):
        inject_risk(TFPPStylePolicy(TFPPConfig.tiny()), decoder_attr="gru")
    with pytest.raises(TypeError, match="torch.nn.Module"):
        inject_risk(object())


# ---- persistence ----------------------------------------------------------------------------------
def test_save_load_roundtrip(pair, tmp_path):
    base, patched = pair
    image, speed, command, _ = _inputs(base.config, 2, 9)
    base.save_pretrained(tmp_path / "base")
    adapter.save_pretrained(patched, tmp_path / "patched")
    assert sorted(p.name for p in (tmp_path / "base").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    loaded = TFPPStylePolicy.from_pretrained(tmp_path / "base")
    loaded_p = adapter.from_pretrained(tmp_path / "patched")
    assert not is_risk_injected(loaded) and is_risk_injected(loaded_p)
    assert not is_risk_injected(adapter.from_pretrained(tmp_path / "base"))
    with pytest.raises(ValueError, match="vlaad_plugin.adapters.tfpp.from_pretrained"):
        TFPPStylePolicy.from_pretrained(tmp_path / "patched")  # policies never import adapters
    with torch.no_grad():
        assert torch.equal(base(image, speed, command).waypoints, loaded(image, speed, command)[0])
        a = patched(image, speed, command, risk=0.7).speed_logits
        assert torch.equal(a, loaded_p(image, speed, command, risk=0.7).speed_logits)


def test_unpatched_checkpoint_into_patched_reports_only_risk(pair, tmp_path):
    base, _ = pair
    fresh = inject_risk(TFPPStylePolicy(base.config, seed=123))
    missing = load_state_dict_allowing_risk(fresh, base.state_dict())
    assert missing and all(k.startswith("risk_") for k in missing)
    result = fresh.load_state_dict(base.state_dict(), strict=False)
    assert all(k.startswith("risk_") for k in result.missing_keys)
    assert not result.unexpected_keys
    base.save_pretrained(tmp_path / "b")
    loaded = adapter.from_pretrained(tmp_path / "b", with_risk=True)
    assert is_risk_injected(loaded) and loaded.missing_risk_keys == missing
    image, speed, command, _ = _inputs(base.config, 2, 4)
    with torch.no_grad():
        diff = (loaded(image, speed, command, risk=0.9)[0] - base(image, speed, command)[0]).abs()
    assert float(diff.max()) <= TOL
    with pytest.raises(KeyError, match="unexpected \\['bogus'\\]"):
        load_state_dict_allowing_risk(fresh, {**base.state_dict(), "bogus": torch.zeros(1)})
    partial = dict(base.state_dict())
    partial.pop("queries")
    with pytest.raises(KeyError, match="missing \\['queries'\\]"):
        load_state_dict_allowing_risk(fresh, partial)


def test_from_pretrained_is_strict(pair, tmp_path):
    from safetensors.torch import load_file, save_file

    base, _ = pair
    d = base.save_pretrained(tmp_path / "m")
    state = load_file(str(d / "model.safetensors"))
    state["extra_weight"] = torch.zeros(1)
    save_file(state, str(d / "model.safetensors"))
    with pytest.raises(RuntimeError, match="extra_weight"):
        TFPPStylePolicy.from_pretrained(d)
    meta = json.loads((d / "config.json").read_text())
    meta["config"]["d_modle"] = 1
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown keys"):
        TFPPStylePolicy.from_pretrained(d)
    assert np.isfinite(base.config.speed_std)
