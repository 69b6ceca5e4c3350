"""VLAAD training losses (paper section 3 and appendix "VLAAD Implementation Details").

- :func:`cosine_embedding_loss`: ``1 - cos`` for matching (video, caption) pairs and ``max(0, cos)``
  for the non-matching pairs of the batch (in-batch negatives).
- :func:`weighted_bce`: BCE on logits with a positive-class weight for class imbalance.
- :class:`UncertaintyWeighting`: homoscedastic uncertainty weighting with learnable log-variances,
  ``L = L_sim / (2 s_sim^2) + L_cls / (2 s_cls^2) + log s_sim^2 + log s_cls^2`` (the paper's formula).
- :func:`lse_pool` / :func:`lse_attention`: temperature log-sum-exp pooling of snippet logits,
  ``z_bag = (logsumexp(g z) - log T) / g``, and its gradient ``softmax(g z)``.
- :func:`mil_cosine_loss`: the MIL-consistent cosine loss: per-snippet cosine terms pooled with the
  LSE attention for positive bags and the uniform mean for negative bags.

Every function accepts an optional padding mask so bags of different lengths can share a batch.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "cosine_matrix",
    "cosine_embedding_loss",
    "weighted_bce",
    "pos_weight_from_labels",
    "UncertaintyWeighting",
    "lse_pool",
    "lse_attention",
    "mil_cosine_loss",
]


def _check_gamma(gamma: float) -> None:
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a finite float > 0, got {gamma!r}")


def cosine_matrix(video: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of every video embedding with every caption embedding.

    Args:
        video: ``(B, ..., D)`` adapted video (or snippet) embeddings.
        text: ``(N, D)`` caption embeddings.

    Returns:
        ``(B, ..., N)`` cosine similarities.
    """
    if video.shape[-1] != text.shape[-1]:
        raise ValueError(
            f"video and caption embeddings must share their last dimension; got video "
            f"{tuple(video.shape)} and text {tuple(text.shape)} (adapter output width != caption "
            "embedding width?)"
        )
    v = F.normalize(video, dim=-1, eps=1e-8)
    t = F.normalize(text, dim=-1, eps=1e-8)
    return v @ t.T  # (B, ..., N)


def _negative_weights(
    b: int, negative_mask: torch.Tensor | None, device: torch.device
) -> torch.Tensor:
    """(B, B) float: 1 for the non-matching pairs that count as negatives, 0 elsewhere."""
    neg = ~torch.eye(b, dtype=torch.bool, device=device)
    if negative_mask is not None:
        if negative_mask.shape != (b, b):
            raise ValueError(
                f"negative_mask must be ({b}, {b}) bool, got {tuple(negative_mask.shape)}"
            )
        neg = neg & negative_mask.to(device=device, dtype=torch.bool)
    return neg.float()


def _flush_tiny(weights: torch.Tensor) -> torch.Tensor:
    """Zero the weights below ``eps**2`` of their dtype (~1.4e-14 in float32).

    Softmax attention with ``gamma = 10`` routinely puts 1e-40-sized weights on the snippets far
    below the bag's maximum; those flow as subnormal floats through the backward pass, where every
    matmul and elementwise op that touches them runs 10-100x slower on x86 CPUs. Rows of the
    attention sum to one (their largest entry is >= 1/T), so an entry below ``eps**2`` contributes
    far less than one float rounding step to any sum it enters: dropping it is a no-op up to
    rounding, but keeps the backward pass free of subnormals.
    """
    tiny = torch.finfo(weights.dtype).eps ** 2
    return weights.masked_fill(weights < tiny, 0.0)


class _CosineToCaptions(torch.autograd.Function):
    """``cos[n, u] = (v_n . r_u) / max(|v_n|, eps)`` for rows ``v (N, D)`` and captions ``r (U, D)``.

    The same value as ``normalize(v) @ r.T`` (captions already unit-norm), with a hand-written
    backward that touches the ``(N, D)`` side twice instead of the ~6 elementwise passes autograd
    takes through ``F.normalize``:
    ``dv_n = s_n (G_n @ r) - s_n^2 (sum_u G_nu cos_nu) v_n`` with ``s_n = 1 / max(|v_n|, eps)``
    (the second term vanishes where the norm is clamped to ``eps``).
    """

    @staticmethod
    def forward(ctx, video, reps, eps):  # noqa: D102 (autograd protocol)
        norm = torch.linalg.vector_norm(video, dim=-1)  # (N,)
        inv = 1.0 / norm.clamp_min(eps)  # (N,)
        cos = (video @ reps.T) * inv.unsqueeze(-1)  # (N, U)
        ctx.save_for_backward(video, reps, inv, cos, norm > eps)
        return cos

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # noqa: D102
        video, reps, inv, cos, unclamped = ctx.saved_tensors
        scaled = grad * inv.unsqueeze(-1)  # (N, U)
        grad_video = grad_reps = None
        if ctx.needs_input_grad[0]:
            coef = -(scaled * cos).sum(-1) * inv * unclamped.to(inv.dtype)  # (N,)
            grad_video = (scaled @ reps).addcmul_(video, coef.unsqueeze(-1))  # (N, D)
        if ctx.needs_input_grad[1]:
            grad_reps = scaled.T @ video  # (U, D)
        return grad_video, grad_reps, None


def _pooled_alignment(
    video: torch.Tensor,
    text: torch.Tensor,
    weights: torch.Tensor,
    negative_mask: torch.Tensor | None,
    caption_ids: torch.Tensor | None,
) -> torch.Tensor:
    """Shared core: snippet-pooled cosine terms, mean positive + mean negative.

    Args:
        video: ``(B, T, D)`` embeddings; text: ``(B, D)``; weights: ``(B, T)`` rows summing to 1.
        negative_mask: ``(B, B)`` bool of pairs allowed as negatives (besides ``i != j``).
        caption_ids: ``(B,)`` ints, equal for equal captions: negatives are the pairs with
            different ids, computed once per distinct caption (same value as the mask
            ``ids[:, None] != ids[None, :]``, cheaper when captions repeat).

    The video side is never normalised as a ``(B, T, D)`` tensor: ``cos = (v . c) / max(|v|,
    eps)`` comes from one matmul against the (normalised) captions and a ``(B, T)`` norm
    (:class:`_CosineToCaptions`), the same value as ``normalize(v) . c`` up to rounding with a
    much cheaper backward; each bag's own-caption cosine is a column of that matrix.
    """
    b, t = video.shape[0], video.shape[1]
    if video.shape[-1] != text.shape[-1]:
        raise ValueError(
            f"video and caption embeddings must share their last dimension; got video "
            f"{tuple(video.shape)} and text {tuple(text.shape)} (adapter output width != caption "
            "embedding width?)"
        )
    c = F.normalize(text, dim=-1, eps=1e-8)  # (B, D)
    own_col = None  # (B,) column of cos holding each bag's own caption, when there is one
    if caption_ids is not None and negative_mask is None:
        if caption_ids.shape != (b,):
            raise ValueError(f"caption_ids must be ({b},), got {tuple(caption_ids.shape)}")
        uniq, inverse, counts = torch.unique(caption_ids, return_inverse=True, return_counts=True)
        first = torch.full((uniq.numel(),), b, dtype=torch.int64, device=c.device)
        first = first.scatter_reduce(0, inverse, torch.arange(b, device=c.device), "amin")
        reps = c[first]  # (U, D) one embedding per distinct caption
        pair_w = counts.to(c.dtype).unsqueeze(0).expand(b, -1).clone()  # (B, U)
        pair_w[torch.arange(b), inverse] = 0.0  # same caption: not a negative
        if torch.equal(reps[inverse], c):  # equal ids carry equal captions (the usual case)
            own_col = inverse
    else:
        reps = c
        pair_w = _negative_weights(b, negative_mask, c.device)  # (B, B)
        own_col = torch.arange(b, device=c.device)
    d = video.shape[-1]
    cos = _CosineToCaptions.apply(video.reshape(b * t, d), reps, 1e-8).view(b, t, -1)  # (B, T, U)
    # Matching pairs: sum_t w_bt (1 - cos(v_bt, c_b)) = 1 - sum_t w_bt cos(v_bt, c_b).
    if own_col is not None:
        own = cos.gather(-1, own_col.view(b, 1, 1).expand(b, t, 1)).squeeze(-1)  # (B, T)
    else:  # equal ids but different caption embeddings: compare each bag with its own
        v = F.normalize(video, dim=-1, eps=1e-8)  # (B, T, D)
        own = (v * c.unsqueeze(1)).sum(-1)  # (B, T)
    pos = (1.0 - (weights * own).sum(-1)).mean()
    neg_terms = torch.einsum("bt,btu->bu", weights, cos.clamp_min(0.0))  # (B, U)
    neg = (neg_terms * pair_w).sum() / pair_w.sum().clamp_min(1.0)
    return pos + neg


def cosine_embedding_loss(
    video: torch.Tensor,
    text: torch.Tensor,
    negative_mask: torch.Tensor | None = None,
    caption_ids: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cosine embedding loss with in-batch negatives.

    ``mean_i (1 - cos(v_i, t_i)) + mean_{i != j, mask} max(0, cos(v_i, t_j))``. The two means are
    added rather than pooled so a large batch does not drown the B positives in B(B-1) negatives.

    Args:
        video: ``(B, D)`` adapted video embeddings.
        text: ``(B, D)`` frozen caption embeddings of the same samples.
        negative_mask: optional ``(B, B)`` bool; ``False`` drops pair (i, j) from the negatives
            (use it for samples that share a caption, which are not true negatives).
        caption_ids: optional ``(B,)`` ints; pairs with equal ids are not negatives (same as
            the mask ``ids[:, None] != ids[None, :]``, computed once per distinct caption).

    Returns:
        Scalar loss.
    """
    if video.dim() != 2 or text.dim() != 2 or video.shape[0] != text.shape[0]:
        raise ValueError(
            f"expected video (B, D) and text (B, D), got {tuple(video.shape)} and "
            f"{tuple(text.shape)}"
        )
    weights = video.new_ones(video.shape[0], 1)
    return _pooled_alignment(video.unsqueeze(1), text, weights, negative_mask, caption_ids)


def pos_weight_from_labels(labels: torch.Tensor) -> torch.Tensor:
    """``n_negative / n_positive`` as a 0-d tensor (1.0 when a class is missing)."""
    labels = labels.float()
    n_pos = labels.sum()
    n_neg = labels.numel() - n_pos
    if n_pos <= 0 or n_neg <= 0:
        return torch.tensor(1.0)
    return (n_neg / n_pos).detach().clone()


def weighted_bce(
    logits: torch.Tensor, labels: torch.Tensor, pos_weight: float | torch.Tensor | None = None
) -> torch.Tensor:
    """Binary cross-entropy on logits with the positive class weighted by ``pos_weight``."""
    if logits.shape != labels.shape:
        raise ValueError(
            f"logits and labels must have the same shape, got {tuple(logits.shape)} and "
            f"{tuple(labels.shape)}"
        )
    pw = None
    if pos_weight is not None:
        pw = torch.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), pos_weight=pw)


class UncertaintyWeighting(nn.Module):
    """Homoscedastic uncertainty weighting of several losses with learnable log-variances.

    For log-variances ``s_k = log sigma_k^2`` (initialised to 0), the total is
    ``sum_k 0.5 * exp(-s_k) * L_k + s_k``, exactly the paper's
    ``L_sim / (2 sigma_sim^2) + L_cls / (2 sigma_cls^2) + log sigma_sim^2 + log sigma_cls^2``.
    """

    def __init__(self, names: tuple[str, ...] = ("sim", "cls")) -> None:
        super().__init__()
        if not names or len(set(names)) != len(names):
            raise ValueError(f"names must be non-empty and unique, got {names!r}")
        self.names = tuple(names)
        self.log_vars = nn.Parameter(torch.zeros(len(names)))

    def forward(self, **losses: torch.Tensor) -> torch.Tensor:
        if set(losses) != set(self.names):
            raise ValueError(f"expected losses {sorted(self.names)}, got {sorted(losses)}")
        total = self.log_vars.new_zeros(())
        for k, name in enumerate(self.names):
            s = self.log_vars[k]
            total = total + 0.5 * torch.exp(-s) * losses[name] + s
        return total

    def weights(self) -> dict[str, float]:
        """The current multiplier ``1 / (2 sigma^2)`` of each loss."""
        w = 0.5 * torch.exp(-self.log_vars.detach())
        return {n: float(w[k]) for k, n in enumerate(self.names)}


def _check_mask(logits: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor | None:
    if mask is None:
        return None
    if mask.shape != logits.shape:
        raise ValueError(
            f"mask must match the snippet logits {tuple(logits.shape)}, got {tuple(mask.shape)}"
        )
    mask = mask.to(device=logits.device, dtype=torch.bool)
    if not bool(mask.any(dim=-1).all()):
        raise ValueError("every bag needs at least one valid snippet; mask has an all-False row")
    return mask


def _lse_value(
    snippet_logits: torch.Tensor, gamma: float, mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(bag logits ``(B,)``, masked scaled logits ``(B, T)``) of LSE pooling."""
    scaled = gamma * snippet_logits  # (B, T)
    if mask is None:
        count = torch.full_like(scaled[..., 0], float(snippet_logits.shape[-1]))
    else:
        scaled = scaled.masked_fill(~mask, float("-inf"))
        count = mask.sum(dim=-1).to(scaled.dtype)
    return (torch.logsumexp(scaled, dim=-1) - torch.log(count)) / gamma, scaled


class _LSEPool(torch.autograd.Function):
    """LSE pooling whose gradient is the attention ``softmax(gamma z)``, tiny entries zeroed."""

    @staticmethod
    def forward(ctx, snippet_logits, gamma, mask):  # noqa: D102 (autograd protocol)
        pooled, scaled = _lse_value(snippet_logits, gamma, mask)
        ctx.save_for_backward(_flush_tiny(torch.softmax(scaled, dim=-1)))  # (B, T)
        return pooled

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # noqa: D102
        (attn,) = ctx.saved_tensors
        return grad.unsqueeze(-1) * attn, None, None  # d z_bag / d z_t = attn_t


def lse_pool(
    snippet_logits: torch.Tensor, gamma: float = 10.0, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Temperature LSE pooling: ``(logsumexp(gamma z) - log T) / gamma`` over the last dim.

    Its gradient is the attention ``softmax(gamma z)`` with entries below ``eps**2`` of the dtype
    set to zero (see :func:`_flush_tiny`: the same value up to rounding, no subnormal floats in
    the backward pass). First derivatives only (no double backward).

    Args:
        snippet_logits: ``(B, T)`` snippet logits ``z_t``.
        gamma: sharpness; ``gamma -> 0`` gives the mean, ``gamma -> inf`` the max.
        mask: optional ``(B, T)`` bool of valid snippets (``T`` then counts valid ones only).

    Returns:
        ``(B,)`` bag logits.
    """
    _check_gamma(gamma)
    mask = _check_mask(snippet_logits, mask)
    if snippet_logits.requires_grad and torch.is_grad_enabled():
        return _LSEPool.apply(snippet_logits, float(gamma), mask)
    return _lse_value(snippet_logits, gamma, mask)[0]


def lse_attention(
    snippet_logits: torch.Tensor, gamma: float = 10.0, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """The LSE-induced attention ``softmax(gamma z)`` (= d z_bag / d z_t); rows sum to one."""
    _check_gamma(gamma)
    mask = _check_mask(snippet_logits, mask)
    scaled = gamma * snippet_logits
    if mask is not None:
        scaled = scaled.masked_fill(~mask, float("-inf"))
    return torch.softmax(scaled, dim=-1)  # (B, T)


def mil_cosine_loss(
    snippet_embeddings: torch.Tensor,
    text: torch.Tensor,
    snippet_logits: torch.Tensor,
    labels: torch.Tensor,
    gamma: float = 10.0,
    mask: torch.Tensor | None = None,
    negative_mask: torch.Tensor | None = None,
    detach_attention: bool = True,
    caption_ids: torch.Tensor | None = None,
) -> torch.Tensor:
    """MIL-consistent cosine embedding loss.

    The cosine embedding terms are computed per snippet (against every caption in the batch) and
    pooled over the snippets of each bag: positive bags with the LSE attention ``softmax(gamma z)``
    (the snippets that drive the bag logit must align with the caption), negative bags with the
    uniform mean (so normal clips cannot align with their caption through one snippet only).

    Args:
        snippet_embeddings: ``(B, T, D)`` adapted snippet embeddings.
        text: ``(B, D)`` caption embeddings of the bags.
        snippet_logits: ``(B, T)`` detector logits of the snippets (for the attention).
        labels: ``(B,)`` bag labels, 1 = collision.
        gamma: LSE temperature (the same as for pooling).
        mask: optional ``(B, T)`` bool of valid snippets.
        negative_mask: optional ``(B, B)`` bool, as in :func:`cosine_embedding_loss`.
        detach_attention: if True (default) the attention is a constant weight, so the cosine loss
            cannot move the detector's logits to pick easier snippets.
        caption_ids: optional ``(B,)`` ints, as in :func:`cosine_embedding_loss`.

    Returns:
        Scalar loss.
    """
    if snippet_embeddings.dim() != 3:
        raise ValueError(
            f"expected snippet embeddings (B, T, D), got {tuple(snippet_embeddings.shape)}"
        )
    b, t, _ = snippet_embeddings.shape
    if snippet_logits.shape != (b, t) or labels.shape != (b,) or text.shape[0] != b:
        raise ValueError(
            f"shape mismatch: snippets {tuple(snippet_embeddings.shape)}, logits "
            f"{tuple(snippet_logits.shape)} (want ({b}, {t})), labels {tuple(labels.shape)} "
            f"(want ({b},)), text {tuple(text.shape)} (want ({b}, D))"
        )
    mask = _check_mask(snippet_logits, mask)
    attn = _flush_tiny(lse_attention(snippet_logits, gamma, mask))  # (B, T)
    if detach_attention:
        attn = attn.detach()
    if mask is None:
        uniform = torch.full_like(attn, 1.0 / t)
    else:
        m = mask.to(attn.dtype)
        uniform = m / m.sum(dim=-1, keepdim=True)
    positive = labels.to(torch.bool).view(b, 1)
    weights = torch.where(positive, attn, uniform)  # (B, T)

    return _pooled_alignment(snippet_embeddings, text, weights, negative_mask, caption_ids)
