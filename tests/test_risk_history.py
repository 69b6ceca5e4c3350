"""The ``hist4`` and ``frames2`` levers of issue 15: a TF++ policy that reads the token's last H
values, or sees its last F frames, a frame apart, instead of the current one. The histories are
causal (no later value, no other episode), the closed loop feeds exactly what the training rows
had, and the risk injection stays an exact no-op at init."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _backends import tiny_driving_data
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.adapters.tfpp import from_pretrained, inject_risk, risk_delta
from vlaad_plugin.pipeline import PRESETS
from vlaad_plugin.pipeline import lever_spec as S
from vlaad_plugin.policies.controller import TFPPAgent
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.recipes.base import check_paper_levers
from vlaad_plugin.recipes.tfpp.dataset import history_rows
from vlaad_plugin.recipes.tfpp.training import finetune, risk_movement, train_bc
from vlaad_plugin.windows import MAX_RISK_HISTORY, TickHistory, causal_window, history_index

CFG = TFPPConfig.tiny()
risks = st.floats(0.0, 1.0, allow_nan=False, width=32)


def risk_history(values, length):
    """One stream's values in time order -> (T, length) histories (`history_index`)."""
    values = np.asarray(values, dtype=np.float32)
    return values[history_index([np.arange(len(values))], length)]


@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(risks, min_size=1, max_size=30),
    future=st.lists(risks, min_size=30, max_size=30),
    length=st.integers(1, 6),
    cut=st.integers(0, 29),
)
def test_history_index_is_causal_and_pads_with_the_first_value(values, future, length, cut):
    values = np.asarray(values, dtype=np.float32)
    hist = risk_history(values, length)  # (T, H)
    assert hist.shape == (len(values), length)
    cut = min(cut, len(values) - 1)
    changed = values.copy()
    changed[cut + 1 :] = np.asarray(future[: len(values) - cut - 1], dtype=np.float32)
    np.testing.assert_array_equal(risk_history(changed, length)[: cut + 1], hist[: cut + 1])
    for t in range(len(values)):  # oldest first; before the start, the first value
        want = [values[max(0, t - k)] for k in range(length - 1, -1, -1)]
        np.testing.assert_array_equal(hist[t], want)
        np.testing.assert_array_equal(hist[t], causal_window(values[: t + 1], length))


@settings(max_examples=60, deadline=None)
@given(
    frames=st.lists(risks, min_size=1, max_size=12),
    length=st.integers(1, 5),
    stride=st.integers(1, 6),
)
def test_closed_loop_history_matches_the_rows_stored_at_the_frame_rate(frames, length, stride):
    """A token updates on every ``stride``-th tick and holds its value between frames; pushing
    every tick into `TickHistory(length, stride)` gives, on every tick of frame k, the history
    `risk_history` gives the fine-tuning row of frame k (rows stored once per frame)."""
    frames = np.asarray(frames, dtype=np.float32)
    per_row = risk_history(frames, length)  # (K, H)
    hist = TickHistory(length, stride)
    for tick in range(len(frames) * stride):
        got = hist.push(frames[tick // stride])
        np.testing.assert_array_equal(got, per_row[tick // stride])
    hist.reset()  # a new episode forgets the old one
    np.testing.assert_array_equal(hist.push(0.25), np.full(length, 0.25, dtype=np.float32))


def test_risk_history_refuses_bad_lengths_and_strides():
    for bad in (0, MAX_RISK_HISTORY + 1, 2.0, True, None):
        with pytest.raises(ValueError, match="length must be an int"):
            TickHistory(bad)
    with pytest.raises(ValueError, match="stride must be an int"):
        TickHistory(2, 0)
    hist = TickHistory(2)
    hist.push(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="one shape"):
        hist.push(np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(ValueError, match="cover rows 0 .. 2 once each"):
        history_index([np.arange(2), np.array([1])], 2)
    with pytest.raises(ValueError, match="risk_history must be an int"):
        inject_risk(TFPPStylePolicy(CFG, seed=0), risk_history=0)


def _data(seed: int = 0):
    return tiny_driving_data(18, seed, shuffle=True)  # 3 episodes of 6 rows, order mixed


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), row=st.integers(0, 17), length=st.integers(1, 5))
def test_history_rows_read_only_earlier_rows_of_the_same_episode(seed, row, length):
    data = _data(seed=seed)
    rng = np.random.default_rng(seed + 1)
    risk = rng.uniform(0, 1, len(data)).astype(np.float32)
    hist = history_rows(data, risk, length)  # (N, H)
    ep, tick = data["episode"], data["tick"]
    later_or_other = (ep != ep[row]) | (tick > tick[row])
    changed = risk.copy()
    changed[later_or_other] = rng.uniform(0, 1, int(later_or_other.sum()))
    np.testing.assert_array_equal(history_rows(data, changed, length)[row], hist[row])
    same = np.flatnonzero(ep == ep[row])
    seq = risk[same[np.argsort(tick[same])]]  # the episode's risks in tick order
    t = int(np.sum(tick[same] < tick[row]))
    np.testing.assert_array_equal(hist[row], causal_window(seq[: t + 1], length))
    with pytest.raises(ValueError, match=r"risk must be \(N,\)"):
        history_rows(data, risk[:-1], length)


def _inputs(b: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (b, 32, 32, 3), generator=g, dtype=torch.uint8)
    return image, torch.rand(b, generator=g) * 10, torch.randint(0, 4, (b,), generator=g)


@settings(max_examples=25, deadline=None)
@given(risk=st.lists(st.lists(risks, min_size=4, max_size=4), min_size=3, max_size=3))
def test_history_injection_is_exact_at_init(risk):
    policy = TFPPStylePolicy(CFG, seed=0).eval()
    patched = inject_risk(policy, risk_history=4).eval()
    image, speed, command = _inputs()
    with torch.no_grad():
        ref = policy(image, speed, command).waypoints
        out = patched(image, speed, command, risk=torch.tensor(risk)).waypoints
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)  # the split token: fp32 rounding


def test_history_policy_reads_every_value_saves_and_refuses_bad_shapes(tmp_path):
    patched = inject_risk(TFPPStylePolicy(CFG, seed=0), risk_history=4).eval()
    assert patched.risk_history_length == 4
    assert inject_risk(TFPPStylePolicy(CFG, seed=0)).risk_history_length == 1
    assert "risk_history" not in inject_risk(TFPPStylePolicy(CFG)).risk_injection_settings
    torch.nn.init.normal_(
        patched.risk_encoder[2].weight, generator=torch.Generator().manual_seed(0)
    )
    base = torch.full((1, 4), 0.5)
    with torch.no_grad():
        ref = risk_delta(patched, base)
        for k in range(4):  # each history value moves the token (the oldest one too)
            moved = base.clone()
            moved[0, k] = 0.9
            assert not torch.allclose(risk_delta(patched, moved), ref)
        assert risk_delta(patched, torch.full((4,), 0.5)).shape == (1, CFG.d_model)
    patched.save_pretrained(tmp_path / "ckpt")
    again = from_pretrained(tmp_path / "ckpt")
    assert again.risk_history_length == 4
    image, speed, command = _inputs(1)
    with torch.no_grad():
        torch.testing.assert_close(
            again(image, speed, command, risk=base).waypoints,
            patched(image, speed, command, risk=base).waypoints,
            atol=0,
            rtol=0,
        )
    for bad, match in (
        (torch.tensor([0.5]), r"history of 4 risks"),
        (torch.full((2, 3), 0.5), r"history of 4 risks"),
        (torch.full((1, 4), 1.5), r"probabilities in \[0, 1\]"),
        (None, r"risk= \(B, 4\)"),
    ):
        with pytest.raises((ValueError, TypeError), match=match):
            risk_delta(patched, bad)


def test_finetune_with_history_builds_it_from_the_episodes(monkeypatch):
    data = _data()
    risk = np.linspace(0, 1, len(data)).astype(np.float32)
    seen = []
    real = train_bc

    def spy(policy, data, **kwargs):
        seen.append(kwargs["risk"])
        return real(policy, data, **kwargs)

    import vlaad_plugin.recipes.tfpp.training as T

    monkeypatch.setattr(T, "train_bc", spy)
    pretrained = TFPPStylePolicy(CFG, seed=0)
    policy, result = finetune(pretrained, data, epochs=1, risk=risk, risk_history=4, log=None)
    np.testing.assert_array_equal(seen[0], history_rows(data, risk, 4))
    assert policy.risk_history_length == 4 and policy.metadata["finetune"]["risk_history"] == 4
    assert result.steps == result.expected_steps
    assert risk_movement(policy)["max_abs"] > 0
    plain, _ = finetune(pretrained, data, epochs=1, risk=risk, log=None)
    assert "risk_history" not in plain.metadata["finetune"]  # the paper's rows: unchanged meta
    with pytest.raises(ValueError, match=r"risk must be \(18, 4\)"):
        real(inject_risk(pretrained, risk_history=4), data, epochs=1, risk=risk, log=None)


class _StepToken:
    """A token whose risk is the tick index / 100, updated every 5th tick (held between)."""

    def __init__(self) -> None:
        self.tick = 0

    def reset(self) -> None:
        self.tick = 0

    def step(self, frame) -> float:
        value = (self.tick // 5) * 5 / 100.0
        self.tick += 1
        return value


def _recording(policy, fed: list):
    forward = policy.forward

    def record(image, *args, risk=None, **kwargs):
        fed.append((torch.as_tensor(image).clone(), None if risk is None else risk.clone()))
        return (
            forward(image, *args, risk=risk, **kwargs)
            if risk is not None
            else forward(image, *args, **kwargs)
        )

    policy.forward = record
    return policy


@pytest.mark.parametrize("stride", [3, DEFAULT_RATES.frame_stride])
def test_agent_feeds_the_policy_the_risk_and_frame_histories(stride):
    config = TFPPConfig.tiny(frame_history=2)
    fed: list = []
    policy = _recording(inject_risk(TFPPStylePolicy(config, seed=0), risk_history=3), fed)
    agent = TFPPAgent(policy, token=_StepToken(), history_stride=stride)
    for _episode in range(2):  # the second episode starts afresh
        agent.reset()
        fed.clear()
        frames = [np.full((32, 32, 3), t, dtype=np.uint8) for t in range(12)]
        risks = []
        for frame in frames:
            agent.act(frame, 5.0)
            risks.append(agent.last["risk"])
        for t, (image, risk) in enumerate(fed):
            back = [max(0, t - k * stride) for k in (2, 1, 0)]
            np.testing.assert_allclose(risk.numpy(), [[risks[i] for i in back]], atol=1e-7)
            want = np.stack([frames[max(0, t - stride)], frames[t]])[None]  # (1, 2, S, S, 3)
            np.testing.assert_array_equal(image.numpy(), want)
    assert TFPPAgent(TFPPStylePolicy(CFG, seed=0))._frame_history is None  # one frame: as before


def test_frame_history_policy_trains_on_each_rows_earlier_frames(monkeypatch):
    config = TFPPConfig.tiny(frame_history=2)
    policy = TFPPStylePolicy(config, seed=0)
    image, speed, command = _inputs(2)
    with pytest.raises(ValueError, match=r"\(B, 2, 32, 32, 3\)"):
        policy(image, speed, command)
    stacked = torch.stack([image, image], dim=1)  # (B, 2, S, S, 3)
    assert policy.eval()(stacked, speed, command).waypoints.shape == (2, config.num_waypoints, 2)
    assert TFPPConfig.from_dict(config.to_dict()) == config
    assert TFPPConfig.from_dict({k: v for k, v in CFG.to_dict().items() if k != "frame_history"})
    with pytest.raises(ValueError, match="frame_history"):
        TFPPConfig.tiny(frame_history=0)
    data = _data()
    seen = []
    real = policy.forward

    def spy(image, *args, **kwargs):
        seen.append(image.clone())
        return real(image, *args, **kwargs)

    monkeypatch.setattr(policy, "forward", spy)
    train_bc(policy, data, epochs=1, log=None)
    samples = torch.cat(seen).numpy()  # (N, 2, S, S, 3): every row once, in shuffled order
    assert len(samples) == len(data)
    index = history_index(data.episodes(), 2)  # (N, 2)
    frames = data["frames"].reshape(len(data), -1)
    for sample in samples:  # (earlier frame, own frame): the own frame names the row
        (row,) = np.flatnonzero((frames == sample[1].reshape(-1)).all(axis=1))
        np.testing.assert_array_equal(sample[0], data["frames"][index[row, 0]])
        earlier = index[row, 0]
        assert data["episode"][earlier] == data["episode"][row]
        assert data["tick"][earlier] == max(0, data["tick"][row] - 5)


def test_hist4_and_frames2_are_named_levers_refused_where_not_implemented():
    (lever,) = S.parse_levers("hist4:oracle+mil+placebo")
    assert (lever.risk_history, lever.rows) == (4, ("oracle", "mil", "placebo"))
    assert S.Lever.from_dict(lever.to_dict()) == lever
    (frames,) = S.parse_levers("frames2+hist4:mil")
    assert (frames.policy_frames, frames.risk_history) == (2, 4)
    assert frames.rows == ("baseline", "no_token", "mil")  # its own checkpoint and control
    assert frames.control() == "frames2+hist4/finetune_no_token"
    assert frames.cell("baseline") == "frames2+hist4/baseline"
    with pytest.raises(ValueError, match="does not combine with a set lever"):
        S.parse_levers("frames2+set4x")
    with pytest.raises(ValueError, match="its own baseline row"):
        S.Lever(name="frames2", policy_frames=2, rows=("no_token", "mil"))
    with pytest.raises(ValueError, match="its baseline row would be the run's own"):
        S.Lever(name="hist4", risk_history=4, rows=("baseline", "mil"))
    with pytest.raises(ValueError, match="policy_frames=2"):
        check_paper_levers(PRESETS["smoke"].replace(policy_frames=2), "sb3")
    assert PRESETS["smoke"].risk_history == 1
    with pytest.raises(ValueError, match="risk_history=4"):
        check_paper_levers(PRESETS["smoke"].replace(risk_history=4), "lerobot")
    with pytest.raises(ValueError, match="risk_history"):
        S.Lever(name="x", risk_history=MAX_RISK_HISTORY + 1)
    with pytest.raises(ValueError, match="risk_history"):
        PRESETS["smoke"].replace(risk_history=0)
