"""The exact split linear that every adapter uses to widen a layer by risk input columns.

``y = base(x_old) + x_risk @ risk_weight.T``: the original layer's ``weight`` / ``bias`` are kept
(same parameters, same state-dict keys, so a checkpoint of the unpatched policy loads with only
``risk_weight`` missing) and the new ``risk_weight`` starts at zero, so the output equals the
original layer's bitwise at init for any risk value (NOTES.md: "split linear").

The math is one; how the input is split into ``(x_old, x_risk)`` is not, and it is part of the
numerics (a sliced view and a gathered copy round the *gradients* differently, up to ~1e-5 on a
batch of 256), so the two splits are two named classes that share everything else:

* :class:`SlicedRiskLinear`: one contiguous block of risk columns, cut out by slicing
  (Stable-Baselines3 heads: ``[features, risk]`` or ``[features, risk, action]``).
* :class:`GatheredRiskLinear`: any set of risk columns, gathered with ``index_select``, with an
  optional elementwise activation moved in front of the split (LeRobot ACT / Diffusion).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

__all__ = ["GatheredRiskLinear", "SlicedRiskLinear", "SplitRiskLinear"]


class SplitRiskLinear(nn.Linear):
    """Base of the split linears: ``F.linear(x_old, weight, bias) + F.linear(x_risk, risk_weight)``.

    Subclasses define :meth:`split`. Registration order (``weight``, ``bias``, ``risk_weight``) is
    that of ``nn.Linear`` plus one parameter, so optimisers and gradient-norm clipping see the
    parameters in the same order as before patching.

    Args:
        base: the original layer, reading ``total_in_features - len(risk_columns)`` inputs; its
            parameters are shared, not copied.
        risk_columns: indices of the risk inputs in the widened input vector.
        total_in_features: width of the widened input.
        activation: an elementwise, parameter-free activation the original applied *before*
            ``base`` (moved in here so it runs on exactly the original tensor layout).
    """

    def __init__(
        self,
        base: nn.Linear,
        risk_columns: Sequence[int],
        total_in_features: int,
        activation: nn.Module | None = None,
    ) -> None:
        nn.Module.__init__(self)
        risk = sorted(int(c) for c in risk_columns)
        if len(set(risk)) != len(risk) or not risk or risk[0] < 0 or risk[-1] >= total_in_features:
            raise ValueError(
                f"risk_columns must be distinct indices in [0, {total_in_features}); got {risk}"
            )
        if total_in_features - len(risk) != base.in_features:
            raise ValueError(
                f"expected base.in_features == total_in_features - len(risk_columns) = "
                f"{total_in_features - len(risk)}, got {base.in_features}"
            )
        self.in_features = base.in_features
        self.out_features = base.out_features
        self.total_in_features = int(total_in_features)
        self.weight = base.weight  # (out, n_old)
        self.bias = base.bias  # (out,) or None
        self.risk_weight = nn.Parameter(
            torch.zeros(
                base.out_features, len(risk), dtype=base.weight.dtype, device=base.weight.device
            )
        )  # (out, n_risk)
        kept = [i for i in range(total_in_features) if i not in set(risk)]
        self.risk_column_indices, self.kept_column_indices = tuple(risk), tuple(kept)
        dev = base.weight.device  # index buffers for `index_select` (not saved: derived)
        self.register_buffer("risk_columns", torch.tensor(risk, device=dev), persistent=False)
        self.register_buffer("kept_columns", torch.tensor(kept, device=dev), persistent=False)
        self.risk_activation = activation  # parameter-free: adds no state-dict keys

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(..., total_in) -> (x_old (..., n_old), x_risk (..., n_risk))``."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (..., total_in) -> (..., out)
        if x.shape[-1] != self.total_in_features:
            raise ValueError(
                f"expected input with last dim {self.total_in_features} (inputs + risk), got "
                f"{tuple(x.shape)}; is the risk appended to the input?"
            )
        x_old, x_risk = self.split(x)
        if self.risk_activation is not None:
            x_old, x_risk = self.risk_activation(x_old), self.risk_activation(x_risk)
        return F.linear(x_old, self.weight, self.bias) + F.linear(x_risk, self.risk_weight)

    def fold(self) -> nn.Linear:
        """One plain ``nn.Linear`` over the widened input (for export); equal up to rounding.

        The ``activation``, if any, is not included: apply it before the folded layer.
        """
        out = nn.Linear(self.total_in_features, self.out_features, bias=self.bias is not None)
        out = out.to(device=self.weight.device, dtype=self.weight.dtype)
        with torch.no_grad():
            out.weight[:, list(self.kept_column_indices)] = self.weight
            out.weight[:, list(self.risk_column_indices)] = self.risk_weight
            if self.bias is not None:
                out.bias.copy_(self.bias)
        return out

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, risk_columns={list(self.risk_column_indices)}, "
            f"out_features={self.out_features}, bias={self.bias is not None}"
        )


class SlicedRiskLinear(SplitRiskLinear):
    """Split linear whose risk columns are one contiguous block ``[risk_index, risk_index + r)``.

    ``x_risk`` is a slice (a view); ``x_old`` a contiguous copy of the other columns.

    Args:
        base: the original layer (``in_features`` without the risk block).
        risk_index: position of the first risk column in the widened input.
        risk_dim: number of risk columns.
    """

    def __init__(self, base: nn.Linear, risk_index: int, risk_dim: int = 1) -> None:
        if not 0 <= risk_index <= base.in_features:
            raise ValueError(f"risk_index must be in [0, {base.in_features}], got {risk_index}")
        cols = range(int(risk_index), int(risk_index) + int(risk_dim))
        super().__init__(base, cols, base.in_features + int(risk_dim))
        self.risk_index = int(risk_index)
        self.risk_dim = int(risk_dim)

    @classmethod
    def from_linear(cls, linear: nn.Linear, risk_index: int, risk_dim: int = 1) -> SlicedRiskLinear:
        """Wrap a layer built for the widened input: its risk columns are dropped, the rest kept.

        A fresh ``nn.Linear`` of the narrow width is created first (it draws its default init
        from torch's RNG, which later draws depend on) and then overwritten with the kept columns.
        """
        width = linear.in_features - risk_dim
        base = nn.Linear(width, linear.out_features, bias=linear.bias is not None)
        base = base.to(device=linear.weight.device, dtype=linear.weight.dtype)
        keep = [c for c in range(linear.in_features) if not risk_index <= c < risk_index + risk_dim]
        with torch.no_grad():
            base.weight.copy_(linear.weight[:, keep])
            if linear.bias is not None:
                base.bias.copy_(linear.bias)
        return cls(base, risk_index, risk_dim)

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        i, r = self.risk_index, self.risk_dim
        risk = x[..., i : i + r]  # (B, r), a view
        if i + r == x.shape[-1]:
            rest = x[..., :i].contiguous()  # (B, in)
        else:
            rest = torch.cat([x[..., :i], x[..., i + r :]], dim=-1)  # (B, in)
        return rest, risk


class GatheredRiskLinear(SplitRiskLinear):
    """Split linear with risk columns anywhere, both parts gathered with ``index_select``
    (contiguous copies). Same arguments as :class:`SplitRiskLinear`."""

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x_old = x.index_select(-1, self.kept_columns)  # (..., n_old), contiguous
        x_risk = x.index_select(-1, self.risk_columns)  # (..., n_risk)
        return x_old, x_risk
