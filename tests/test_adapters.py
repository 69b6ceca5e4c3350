"""One adapter pattern: every policy-stack adapter exposes the same verbs with the same meaning."""

from __future__ import annotations

import importlib
import inspect

import pytest
import torch
from torch import nn

from vlaad_plugin import adapters

torch.set_num_threads(1)
VERBS = ("inject_risk", "is_risk_injected", "risk_parameters", "save_pretrained", "from_pretrained")


def _tfpp():
    from vlaad_plugin.policies import TFPPConfig, TFPPStylePolicy

    return TFPPStylePolicy(TFPPConfig.tiny(), seed=0).eval()


def _sb3():
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3 import PPO

    env = gym.make("CartPole-v1")
    return PPO("MlpPolicy", env, seed=0, device="cpu", n_steps=8, batch_size=8,
               policy_kwargs={"net_arch": [8]})  # fmt: skip


def _lerobot():
    pytest.importorskip("lerobot")
    from _backends import tiny_lerobot_policy

    return tiny_lerobot_policy("act")


# name -> (a tiny real policy, the nn.Module whose state dict holds the weights)
CATALOGUE = {
    "tfpp": (_tfpp, lambda p: p),
    "sb3": (_sb3, lambda m: m.policy),
    "lerobot": (_lerobot, lambda p: p),
}


@pytest.fixture(scope="module", params=sorted(CATALOGUE))
def case(request):
    name = request.param
    build, module_of = CATALOGUE[name]
    adapter = importlib.import_module(f"vlaad_plugin.adapters.{name}")
    original = build()
    return name, adapter, original, adapter.inject_risk(original), module_of


def test_the_protocol_is_written_down_once():
    for verb in VERBS:
        assert f"``{verb}(" in adapters.__doc__, verb


def test_every_adapter_exposes_the_verbs(case):
    _, adapter, _, _, _ = case
    for verb in VERBS:
        assert callable(getattr(adapter, verb)) and verb in adapter.__all__, verb
    assert list(inspect.signature(adapter.save_pretrained).parameters)[1] == "directory"
    assert list(inspect.signature(adapter.from_pretrained).parameters)[0] == "directory"


def test_inject_returns_a_patched_copy(case):
    _, adapter, original, patched, _ = case
    assert patched is not original
    assert adapter.is_risk_injected(patched) and not adapter.is_risk_injected(original)
    assert adapter.risk_parameters(original) == {}


def _last_connections(names: list[str]) -> list[str]:
    """Per new risk branch (the path up to its first ``risk_*`` part), its last layer's parameters:
    a bare parameter (``...risk_weight``) is its own last connection; in a ``risk_encoder.<i>``
    stack it is the parameters of the highest index ``i``."""
    branches: dict[str, list[str]] = {}
    for n in names:
        parts = n.split(".")
        k = next(i for i, p in enumerate(parts) if p.startswith("risk_"))
        branches.setdefault(".".join(parts[: k + 1]), []).append(n)
    last = []
    for root, members in branches.items():
        if members == [root]:
            last.append(root)
            continue
        top = max(int(m[len(root) + 1 :].split(".")[0]) for m in members)
        last += [m for m in members if m.startswith(f"{root}.{top}.")]
    return last


def test_risk_parameters_are_named_risk_and_zero_at_their_last_connection(case):
    _, adapter, _, patched, module_of = case
    params = adapter.risk_parameters(patched)
    assert params and all(isinstance(p, nn.Parameter) for p in params.values())
    assert all(any(part.startswith("risk_") for part in n.split(".")) for n in params)
    state = module_of(patched).state_dict()
    assert set(params) <= set(state)
    last = _last_connections(sorted(params))
    assert last and all(float(params[n].abs().max()) == 0.0 for n in last)
    assert all(p.requires_grad for p in params.values())


def test_save_pretrained_from_pretrained_round_trip(case, tmp_path):
    _, adapter, original, _, module_of = case
    patched = adapter.inject_risk(original)
    with torch.no_grad():  # a fine-tuned risk branch must survive the round trip
        for p in adapter.risk_parameters(patched).values():
            p.add_(0.5)
    adapter.save_pretrained(patched, tmp_path / "ckpt")
    loaded = adapter.from_pretrained(tmp_path / "ckpt")
    assert adapter.is_risk_injected(loaded)
    want, got = adapter.risk_parameters(patched), adapter.risk_parameters(loaded)
    assert want.keys() == got.keys()
    assert all(torch.equal(want[k].detach().cpu(), got[k].detach().cpu()) for k in want)
    a, b = module_of(patched).state_dict(), module_of(loaded).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k].cpu(), b[k].cpu()) for k in a)


# ---- the shared split linear (vlaad_plugin.adapters.layers) ---------------------------------------
@pytest.mark.parametrize("risk_index", [0, 2, 5])
def test_split_linears_share_the_math_and_are_exact_at_init(risk_index):
    from vlaad_plugin.adapters.layers import GatheredRiskLinear, SlicedRiskLinear

    torch.manual_seed(0)
    wide = nn.Linear(6, 4)  # built for [x_old (5), risk (1)] with the risk at risk_index
    sliced = SlicedRiskLinear.from_linear(wide, risk_index)
    gathered = GatheredRiskLinear(sliced_base(sliced), [risk_index], 6)
    x = torch.randn(9, 6)
    old = torch.cat([x[:, :risk_index], x[:, risk_index + 1 :]], dim=1)  # (9, 5)
    want = nn.functional.linear(old, sliced.weight, sliced.bias)
    assert torch.equal(sliced(x), want) and torch.equal(gathered(x), want)
    assert list(sliced.state_dict()) == ["weight", "bias", "risk_weight"]
    with torch.no_grad():
        sliced.risk_weight.normal_()
    torch.testing.assert_close(sliced.fold()(x), sliced(x))
    torch.testing.assert_close(
        gathered(x) + x[:, risk_index : risk_index + 1] @ sliced.risk_weight.T, sliced(x)
    )
    with pytest.raises(ValueError, match="last dim 6"):
        sliced(torch.randn(2, 5))


def sliced_base(layer: nn.Linear) -> nn.Linear:
    """A plain ``nn.Linear`` sharing ``layer``'s narrow weight and bias."""
    base = nn.Linear(layer.in_features, layer.out_features)
    base.weight, base.bias = layer.weight, layer.bias
    return base
