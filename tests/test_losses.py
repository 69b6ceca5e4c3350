"""Tests for vlaad_plugin.training.losses: hand-computed values, LSE limits, attention."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.training import losses as L

torch.set_num_threads(1)


def test_cosine_embedding_loss_hand_computed():
    # v0 = t0 (cos 1), v1 . t1 = 0 (cos 0); cos(v0, t1) = 0, cos(v1, t0) = -1/sqrt(2) -> 0.
    video = torch.tensor([[1.0, 0.0], [-1.0, 1.0]])
    text = torch.tensor([[2.0, 0.0], [1.0, 1.0]])
    # positives: 1 - 1 = 0 and 1 - 0 = 1 -> mean 0.5
    # negatives: cos(v0,t1) = 1/sqrt2 -> 0.7071; cos(v1,t0) = -1/sqrt2 -> 0 -> mean 0.35355
    want = 0.5 + 0.5 / math.sqrt(2)
    got = L.cosine_embedding_loss(video, text)
    assert got.item() == pytest.approx(want, abs=1e-6)


def test_cosine_embedding_loss_negative_mask_drops_pairs():
    video = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    text = torch.tensor([[1.0, 1.0], [1.0, 1.0]])  # shared caption
    # positives: 1 - 1/sqrt2 each; negatives: cos 1/sqrt2 each
    full = L.cosine_embedding_loss(video, text)
    assert full.item() == pytest.approx(1.0, abs=1e-6)
    masked = L.cosine_embedding_loss(video, text, negative_mask=torch.zeros(2, 2, dtype=torch.bool))
    assert masked.item() == pytest.approx(1 - 1 / math.sqrt(2), abs=1e-6)


def test_cosine_loss_width_mismatch_message():
    with pytest.raises(ValueError, match="share their last dimension"):
        L.cosine_embedding_loss(torch.ones(2, 3), torch.ones(2, 4))


def test_weighted_bce_hand_computed():
    logits = torch.tensor([0.0, 2.0])
    labels = torch.tensor([1.0, 0.0])
    # pos: 3 * log(2); neg: log(1 + e^2)
    want = (3 * math.log(2) + math.log(1 + math.exp(2))) / 2
    assert L.weighted_bce(logits, labels, pos_weight=3.0).item() == pytest.approx(want, rel=1e-6)
    assert L.pos_weight_from_labels(torch.tensor([1, 0, 0, 0])).item() == pytest.approx(3.0)
    assert L.pos_weight_from_labels(torch.tensor([0, 0])).item() == 1.0


def test_uncertainty_weighting_formula_and_grad():
    uw = L.UncertaintyWeighting()
    with torch.no_grad():
        uw.log_vars.copy_(torch.tensor([math.log(2.0), math.log(0.5)]))
    sim, cls = torch.tensor(0.8), torch.tensor(0.3)
    # 1/(2*2)*0.8 + 1/(2*0.5)*0.3 + log 2 + log 0.5
    want = 0.8 / 4 + 0.3 / 1 + math.log(2) + math.log(0.5)
    total = uw(sim=sim, cls=cls)
    assert total.item() == pytest.approx(want, rel=1e-6)
    total.backward()
    # d/ds (0.5 e^-s L + s) = 1 - 0.5 e^-s L
    g = uw.log_vars.grad
    assert g[0].item() == pytest.approx(1 - 0.25 * 0.8, rel=1e-5)
    assert g[1].item() == pytest.approx(1 - 1.0 * 0.3, rel=1e-5)
    with pytest.raises(ValueError, match="expected losses"):
        uw(sim=sim)


def test_lse_hand_computed():
    z = torch.tensor([[0.0, math.log(3.0)]])
    # gamma 1: log(1 + 3) - log 2 = log 2
    assert L.lse_pool(z, gamma=1.0).item() == pytest.approx(math.log(2.0), rel=1e-6)
    attn = L.lse_attention(z, gamma=1.0)
    assert attn.tolist()[0] == pytest.approx([0.25, 0.75], rel=1e-6)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.floats(-5, 5, allow_nan=False), min_size=1, max_size=12),
)
def test_lse_limits_and_attention(values):
    z = torch.tensor([values], dtype=torch.float64)
    # gamma -> 0: mean; gamma -> inf: max
    assert L.lse_pool(z, gamma=1e-6).item() == pytest.approx(z.mean().item(), abs=1e-4)
    # with T snippets, LSE at gamma is within log(T)/gamma of the max
    big = L.lse_pool(z, gamma=1e4).item()
    assert z.max().item() - math.log(len(values)) / 1e4 - 1e-9 <= big <= z.max().item() + 1e-9
    # mean <= LSE <= max for any gamma
    mid = L.lse_pool(z, gamma=10.0).item()
    assert z.mean().item() - 1e-9 <= mid <= z.max().item() + 1e-9
    attn = L.lse_attention(z, gamma=10.0)
    assert attn.sum().item() == pytest.approx(1.0, abs=1e-9)
    assert (attn >= 0).all()


def test_lse_attention_is_the_gradient():
    z = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    L.lse_pool(z, gamma=10.0).sum().backward()
    torch.testing.assert_close(z.grad, L.lse_attention(z.detach(), gamma=10.0))


def test_lse_mask_equals_truncation():
    z = torch.randn(2, 6)
    mask = torch.tensor([[True] * 4 + [False] * 2, [True] * 6])
    pooled = L.lse_pool(z, 10.0, mask)
    assert pooled[0].item() == pytest.approx(L.lse_pool(z[:1, :4], 10.0).item(), abs=1e-6)
    assert pooled[1].item() == pytest.approx(L.lse_pool(z[1:], 10.0).item(), abs=1e-6)
    attn = L.lse_attention(z, 10.0, mask)
    assert attn[0, 4:].abs().sum().item() == 0.0
    with pytest.raises(ValueError, match="at least one valid snippet"):
        L.lse_pool(z, 10.0, torch.zeros(2, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match="gamma"):
        L.lse_pool(z, 0.0)


def test_mil_cosine_loss_reduces_to_clip_loss_for_one_snippet():
    v = torch.randn(4, 1, 8)
    t = torch.randn(4, 8)
    z = torch.randn(4, 1)
    y = torch.tensor([1, 0, 1, 0])
    got = L.mil_cosine_loss(v, t, z, y)
    want = L.cosine_embedding_loss(v[:, 0], t)
    assert got.item() == pytest.approx(want.item(), abs=1e-6)


def test_mil_cosine_loss_weighting_hand_computed():
    # One positive bag (B = 1, no negatives): 2 snippets, one aligned (cos 1), one orthogonal.
    v = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    t = torch.tensor([[1.0, 0.0]])
    z = torch.tensor([[0.0, math.log(3.0)]])  # gamma 1 -> attention [0.25, 0.75]
    pos = L.mil_cosine_loss(v, t, z, torch.tensor([1]), gamma=1.0)
    assert pos.item() == pytest.approx(0.25 * 0.0 + 0.75 * 1.0, abs=1e-6)
    neg = L.mil_cosine_loss(v, t, z, torch.tensor([0]), gamma=1.0)
    assert neg.item() == pytest.approx(0.5, abs=1e-6)  # uniform mean


def test_mil_cosine_loss_detached_attention_no_grad_to_logits():
    v = torch.randn(3, 4, 6, requires_grad=True)
    z = torch.randn(3, 4, requires_grad=True)
    loss = L.mil_cosine_loss(v, torch.randn(3, 6), z, torch.tensor([1, 0, 1]))
    loss.backward()
    assert z.grad is None or z.grad.abs().sum().item() == 0.0
    assert v.grad.abs().sum().item() > 0
    z2 = z.detach().clone().requires_grad_(True)
    L.mil_cosine_loss(
        v.detach(), torch.randn(3, 6), z2, torch.tensor([1, 0, 1]), detach_attention=False
    ).backward()
    assert z2.grad.abs().sum().item() > 0


def test_mil_cosine_loss_shape_errors():
    with pytest.raises(ValueError, match="shape mismatch"):
        L.mil_cosine_loss(torch.randn(2, 3, 4), torch.randn(2, 4), torch.randn(2, 2), torch.ones(2))


@settings(max_examples=15, deadline=None)
@given(
    st.lists(st.integers(0, 3), min_size=2, max_size=7),
    st.integers(1, 4),
    st.integers(0, 2**16),
)
def test_caption_id_dedup_equals_negative_mask(ids, t, seed):
    g = torch.Generator().manual_seed(seed)
    b = len(ids)
    ids_t = torch.tensor(ids)
    table = torch.randn(4, 5, generator=g, dtype=torch.float64)
    text = table[ids_t]  # equal ids -> equal captions
    v = torch.randn(b, t, 5, generator=g, dtype=torch.float64)
    z = torch.randn(b, t, generator=g, dtype=torch.float64)
    y = torch.randint(0, 2, (b,), generator=g)
    neg = ids_t[:, None] != ids_t[None, :]
    by_mask = L.mil_cosine_loss(v, text, z, y, negative_mask=neg)
    by_ids = L.mil_cosine_loss(v, text, z, y, caption_ids=ids_t)
    assert by_ids.item() == pytest.approx(by_mask.item(), abs=1e-10)
    clip_mask = L.cosine_embedding_loss(v[:, 0], text, neg)
    clip_ids = L.cosine_embedding_loss(v[:, 0], text, caption_ids=ids_t)
    assert clip_ids.item() == pytest.approx(clip_mask.item(), abs=1e-10)


def _reference_alignment(v, text, w, ids):
    """The pre-optimisation formula: normalise everything, dense (B, B) negative mask."""
    vn, c = F.normalize(v, dim=-1, eps=1e-8), F.normalize(text, dim=-1, eps=1e-8)
    pos = (1 - (w * (vn * c[:, None]).sum(-1)).sum(-1)).mean()
    neg_w = ((ids[:, None] != ids[None, :]) & ~torch.eye(len(ids), dtype=torch.bool)).double()
    cos = torch.einsum("btd,ud->btu", vn, c).clamp_min(0)
    return pos + (torch.einsum("bt,btu->bu", w, cos) * neg_w).sum() / neg_w.sum().clamp_min(1)


def test_fast_mil_cosine_matches_reference_values_and_grads():
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 4, (12,), generator=g)
    text = torch.randn(4, 6, generator=g, dtype=torch.float64)[ids]
    v = torch.randn(12, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    v2 = v.detach().clone().requires_grad_(True)
    z = torch.randn(12, 5, generator=g, dtype=torch.float64)
    y = torch.randint(0, 2, (12,), generator=g)
    got = L.mil_cosine_loss(v, text, z, y, caption_ids=ids)
    w = torch.where(y.bool()[:, None], torch.softmax(10 * z, -1), torch.full_like(z, 0.2))
    want = _reference_alignment(v2, text, w, ids)
    torch.testing.assert_close(got, want)
    got.backward(), want.backward()
    torch.testing.assert_close(v.grad, v2.grad)


def test_cosine_to_captions_gradcheck():
    g = torch.Generator().manual_seed(1)
    v = torch.randn(7, 5, generator=g, dtype=torch.float64, requires_grad=True)
    r = F.normalize(torch.randn(3, 5, generator=g, dtype=torch.float64), dim=-1).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: L._CosineToCaptions.apply(a, b, 1e-8), (v, r))


def test_lse_pool_backward_has_no_subnormals():
    z = torch.tensor([[0.0, -4.0, 5.0]], requires_grad=True)  # gamma 10: an e^-90 weight
    L.lse_pool(z, 10.0).sum().backward()
    tiny = torch.finfo(torch.float32).tiny
    assert not ((z.grad != 0) & (z.grad.abs() < tiny)).any()
    assert z.grad[0, 2].item() > 0.99
