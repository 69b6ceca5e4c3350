"""Inject the VLAAD risk token into a TF++-style transformer-decoder policy, exactly.

Appending a zero token to a decoder's memory is *not* a no-op: its key and value are the projection
biases and it takes a share of every softmax. The exact scheme used here *splits the global-state
token*:

* ``risk_token = state_token + Δ(risk)``, with ``Δ`` a small MLP whose **last** layer is
  zero-initialised (so ``Δ = 0`` at init while gradients still reach it);
* the memory grows by one token (the risk token, appended last);
* a fixed additive ``memory_mask`` of ``-ln 2`` on the two columns (state, risk): while the two
  tokens are identical they together carry exactly the attention weight the one state token had,
  so every layer's output is unchanged (up to fp32 rounding, ~1e-7).

The decoder pattern a module must follow (``TFPPStylePolicy`` does):

1. its ``forward`` builds a memory tensor ``(B, S, D)`` (or ``(S, B, D)`` when the decoder is not
   ``batch_first``) that contains the global-state token at index ``state_index`` (default: the
   module's ``state_token_index`` attribute, else ``-1``, the last token);
2. it passes that memory to ``self.<decoder_attr>(tgt, memory, ...)`` (``decoder_attr`` may be a
   dotted path), a module whose ``forward`` has a ``memory_mask`` argument that is *added* to the
   cross-attention logits as a float mask of shape ``(T, S)`` or ``(B * heads, T, S)``, and
   optionally ``memory_key_padding_mask`` ``(B, S)`` — exactly ``nn.TransformerDecoder``'s
   contract;
3. the memory's last dimension is ``d_model`` (read from ``config.d_model``, the decoder's first
   layer, or the ``d_model`` argument).

How the risk is passed: the patched module's ``forward`` takes one extra keyword, ``risk`` — a
float or a ``(B,)`` / ``(B, 1)`` tensor / array of probabilities in ``[0, 1]`` (with
``risk_history=H > 1``: ``(B, H)``, the last H token values oldest first,
`vlaad_plugin.windows.TickHistory`) — and is otherwise called as before. New parameters live
under ``risk_encoder`` (``risk_*``). The patched module's class is a generated subclass, so
``isinstance`` checks against the original class still hold; ``risk_injection_settings`` records
the settings for ``save_pretrained``.

The adapter verbs (see :mod:`vlaad_plugin.adapters`): :func:`inject_risk`, :func:`is_risk_injected`,
:func:`risk_parameters`, :func:`save_pretrained` and :func:`from_pretrained` — the last is the route
for risk-injected ``TFPPStylePolicy`` checkpoints (``TFPPStylePolicy.from_pretrained`` loads plain
ones only).
"""

from __future__ import annotations

import copy
import inspect
import math
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vlaad_plugin.policies.tfpp import (
    TFPPConfig,
    TFPPStylePolicy,
    load_state_dict_allowing_risk,
    read_checkpoint,
)
from vlaad_plugin.windows import check_history_length

__all__ = [
    "LOGIT_EPS",
    "LOG_HALF",
    "RISK_INPUTS",
    "RISK_PREFIX",
    "from_pretrained",
    "inject_risk",
    "is_risk_injected",
    "risk_delta",
    "risk_parameters",
    "save_pretrained",
]

RISK_PREFIX = "risk_"
LOG_HALF = -math.log(2.0)
RISK_INPUTS = ("probability", "logit")
"""What the risk MLP reads (`inject_risk`'s ``risk_input``)."""
LOGIT_EPS = 1e-4
"""The ``"logit"`` input clips the probability to [LOGIT_EPS, 1 - LOGIT_EPS]."""

_POLICY_CLASSES: dict[type, type] = {}
_DECODER_CLASSES: dict[type, type] = {}


def is_risk_injected(policy: nn.Module) -> bool:
    """True when ``policy`` was returned by :func:`inject_risk`."""
    return isinstance(policy, _RiskPolicyMixin)


def risk_parameters(policy: nn.Module) -> dict[str, nn.Parameter]:
    """The parameters :func:`inject_risk` added, by state-dict key (``risk_encoder.*``)."""
    return {n: p for n, p in policy.named_parameters() if n.startswith(RISK_PREFIX)}


def save_pretrained(
    policy: TFPPStylePolicy, directory: str | os.PathLike, *, metadata: dict[str, Any] | None = None
) -> Path:
    """Save a (plain or risk-injected) ``TFPPStylePolicy``: ``policy.save_pretrained(directory)``,
    which records the injection settings so :func:`from_pretrained` rebuilds the same module."""
    if not isinstance(policy, TFPPStylePolicy):
        raise TypeError(f"expected a TFPPStylePolicy, got {type(policy).__name__}")
    return policy.save_pretrained(directory, metadata=metadata)


def from_pretrained(
    directory: str | os.PathLike,
    *,
    map_location: str | torch.device = "cpu",
    with_risk: bool = False,
) -> TFPPStylePolicy:
    """Load a ``TFPPStylePolicy`` directory, re-applying :func:`inject_risk` when it was saved
    patched (strict keys; safetensors only); returned in eval mode.

    ``with_risk=True`` returns a risk-injected policy also from an unpatched checkpoint: the fresh
    ``risk_*`` parameters are then the only keys allowed to be missing (listed in
    ``policy.missing_risk_keys``) — the pretrained-checkpoint -> fine-tune path.
    """
    meta, state = read_checkpoint(directory, map_location=map_location)
    policy = TFPPStylePolicy(TFPPConfig.from_dict(meta["config"]))
    if "risk_injection" in meta:
        policy = inject_risk(policy, **meta["risk_injection"])
    policy.missing_risk_keys = []
    if with_risk and "risk_injection" not in meta:
        policy = inject_risk(policy, inplace=True)
        policy.missing_risk_keys = load_state_dict_allowing_risk(policy, state)
    else:
        policy.load_state_dict(state, strict=True)
    policy.metadata = dict(meta.get("metadata", {}))
    return policy.to(map_location).eval()


def inject_risk(
    policy: nn.Module,
    *,
    decoder_attr: str = "decoder",
    state_index: int | None = None,
    hidden: int = 32,
    d_model: int | None = None,
    batch_first: bool | None = None,
    inplace: bool = False,
    seed: int = 0,
    risk_input: str = "probability",
    risk_history: int = 1,
) -> nn.Module:
    """Return ``policy`` patched to consume the risk token (outputs identical at init).

    Args:
        policy: a module following the decoder pattern in this module's docstring.
        decoder_attr: (dotted) attribute path of the decoder inside ``policy``.
        state_index: index of the global-state token in the memory; default: the policy's
            ``state_token_index`` attribute, else ``-1``.
        hidden: hidden width of the risk MLP ``Δ``.
        d_model: memory token width; inferred when omitted.
        batch_first: memory layout; inferred from ``nn.TransformerDecoder`` layers when omitted.
        inplace: patch ``policy`` itself instead of a deep copy.
        seed: seeds the risk MLP's first layer, drawn from a generator of its own: the global
            torch RNG is neither read nor advanced, so injecting the token changes nothing else
            of a training run (its data order, its dropout masks).
        risk_input: what the risk MLP reads: ``"probability"`` (the paper: ``2 p - 1`` in
            [-1, 1]) or ``"logit"`` (``log(p / (1 - p))``, ``p`` clipped to [1e-4, 1 - 1e-4]:
            about [-9.2, 9.2]; a lever of issue 15 that spreads the low risks apart). Saved with
            the checkpoint.
        risk_history: how many token values the risk MLP reads: 1 (the paper: the current
            risk) or ``H`` (a lever of issue 15: the last H values at the token's frame rate,
            oldest first, `vlaad_plugin.windows.TickHistory`; ``risk=`` is then ``(B, H)``). Saved
            with the checkpoint.

    Returns:
        The patched module; call it as before plus ``risk=`` (see the module docstring).
    """
    if not isinstance(policy, nn.Module):
        raise TypeError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
    if is_risk_injected(policy):
        raise ValueError("policy already has a risk token (inject_risk was applied twice?)")
    if isinstance(hidden, bool) or not isinstance(hidden, int) or hidden < 1:
        raise ValueError(f"hidden must be an int >= 1, got {hidden!r}")
    if risk_input not in RISK_INPUTS:
        raise ValueError(f"risk_input: expected one of {RISK_INPUTS}, got {risk_input!r}")
    check_history_length(risk_history, "risk_history")
    try:
        decoder = policy.get_submodule(decoder_attr)
    except AttributeError as err:
        raise ValueError(
            f"policy has no decoder at {decoder_attr!r}; pass decoder_attr= the attribute path "
            f"of its transformer decoder ({type(policy).__name__} children: "
            f"{[n for n, _ in policy.named_children()]})"
        ) from err
    params = inspect.signature(type(decoder).forward).parameters
    if "memory_mask" not in params:
        raise TypeError(
            f"{type(decoder).__name__}.forward has no memory_mask argument; the exact scheme needs "
            "an additive float cross-attention mask like nn.TransformerDecoder's"
        )
    if state_index is None:
        state_index = int(getattr(policy, "state_token_index", -1))
    if d_model is None:
        d_model = _infer_d_model(policy, decoder)
    if batch_first is None:
        batch_first = _infer_batch_first(decoder)

    if not inplace:
        policy = copy.deepcopy(policy)
        decoder = policy.get_submodule(decoder_attr)
    try:
        device = next(policy.parameters()).device
    except StopIteration:
        device = torch.device("cpu")
    with torch.random.fork_rng(devices=[]):  # the global RNG state is restored afterwards
        torch.manual_seed(int(seed))
        risk_encoder = nn.Sequential(
            nn.Linear(risk_history, hidden), nn.ReLU(), nn.Linear(hidden, d_model)
        )
    # Zero only the last connection: Δ = 0 at init, and dL/dW_last = grad * hidden != 0.
    nn.init.zeros_(risk_encoder[2].weight)
    nn.init.zeros_(risk_encoder[2].bias)
    policy.risk_encoder = risk_encoder.to(device)

    policy.__class__ = _patched_class(type(policy), _POLICY_CLASSES, _RiskPolicyMixin)
    decoder.__class__ = _patched_class(type(decoder), _DECODER_CLASSES, _RiskDecoderMixin)
    decoder._risk_delta = None
    decoder._risk_state_index = state_index
    decoder._risk_batch_first = batch_first
    policy._risk_decoder_attr = decoder_attr
    policy.risk_injection_settings = {
        "decoder_attr": decoder_attr,
        "state_index": state_index,
        "hidden": hidden,
        "d_model": d_model,
        "batch_first": batch_first,
        "seed": int(seed),
        "risk_input": risk_input,
    }
    if risk_history != 1:  # (the paper's checkpoints keep their settings unchanged)
        policy.risk_injection_settings["risk_history"] = risk_history
    return policy


def _patched_class(base: type, cache: dict[type, type], mixin: type) -> type:
    if base not in cache:
        cache[base] = type(f"RiskInjected{base.__name__}", (mixin, base), {})
    return cache[base]


def _infer_d_model(policy: nn.Module, decoder: nn.Module) -> int:
    cfg = getattr(policy, "config", None)
    if isinstance(getattr(cfg, "d_model", None), int):
        return cfg.d_model
    layers = getattr(decoder, "layers", None)
    if layers is not None and len(layers) and hasattr(layers[0], "multihead_attn"):
        return int(layers[0].multihead_attn.embed_dim)
    raise ValueError("cannot infer the memory width; pass d_model=")


def _infer_batch_first(decoder: nn.Module) -> bool:
    layers = getattr(decoder, "layers", None)
    if layers is not None and len(layers) and hasattr(layers[0], "multihead_attn"):
        return bool(layers[0].multihead_attn.batch_first)
    if hasattr(decoder, "batch_first"):
        return bool(decoder.batch_first)
    raise ValueError("cannot infer the decoder's memory layout; pass batch_first=")


def _risk_tensor(risk: Any, device: torch.device, history: int = 1) -> torch.Tensor:
    """``risk=`` as ``(B, history)`` float32 probabilities (validated)."""
    if risk is None:
        shape = "(B,)" if history == 1 else f"(B, {history})"
        raise TypeError(f"this policy has a risk token: call it with risk= {shape} probabilities")
    r = torch.as_tensor(risk, device=device)
    if r.dtype == torch.bool or not (r.dtype.is_floating_point or r.dtype in _INT_DTYPES):
        raise TypeError(f"risk must be float probabilities in [0, 1], got dtype {r.dtype}")
    r = r.to(torch.float32)
    if history == 1:
        if r.ndim == 2 and r.shape[1] == 1:
            r = r[:, 0]
        if r.ndim > 1:
            raise ValueError(f"risk must be a scalar, (B,) or (B, 1), got shape {tuple(r.shape)}")
        r = r.reshape(-1, 1)  # (B, 1)
    else:
        if r.ndim == 1:
            r = r[None]  # one sample's history
        if r.ndim != 2 or r.shape[1] != history:
            raise ValueError(
                f"this policy reads a history of {history} risks (oldest first): risk must be "
                f"({history},) or (B, {history}), got shape {tuple(r.shape)}"
            )
    if r.numel() and (not torch.isfinite(r).all() or r.min() < 0 or r.max() > 1):
        raise ValueError(
            f"risk must be probabilities in [0, 1], got values in [{float(r.min())}, "
            f"{float(r.max())}] — a logit? apply a sigmoid (RiskToken.step returns probabilities)"
        )
    return r  # (B, history)


_INT_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


def risk_delta(policy: nn.Module, risk: Any) -> torch.Tensor:
    """``Δ(risk)``, ``(B, D)``: what a risk-injected policy adds to its state token for ``risk``
    (probabilities in [0, 1], scalar or ``(B,)``; ``(B, H)`` for a ``risk_history=H`` policy),
    read as the injection's ``risk_input`` says."""
    if not is_risk_injected(policy):
        raise ValueError("risk_delta: the policy has no risk input (apply inject_risk first)")
    history = policy.risk_history_length
    r = _risk_tensor(risk, policy.risk_encoder[0].weight.device, history)  # (B, H)
    if policy.risk_injection_settings.get("risk_input", "probability") == "logit":
        x = torch.logit(r, eps=LOGIT_EPS)  # (B, H)
    else:
        x = 2.0 * r - 1.0  # (B, H)
    return policy.risk_encoder(x)  # (B, D)


class _RiskPolicyMixin:
    """Forward with ``risk=``: computes Δ(risk) and hands it to the patched decoder."""

    reads_risk = True

    @property
    def risk_history_length(self) -> int:
        """How many token values it reads per sample: 1 (the paper) or ``inject_risk``'s
        ``risk_history`` (``risk=`` is then ``(B, H)``, oldest first)."""
        return int(self.risk_injection_settings.get("risk_history", 1))

    def forward(self, *args, risk=None, **kwargs):
        delta = risk_delta(self, risk)  # (B, D)
        decoder = self.get_submodule(self._risk_decoder_attr)
        decoder._risk_delta = delta
        try:
            return super().forward(*args, **kwargs)
        finally:
            decoder._risk_delta = None


class _RiskDecoderMixin:
    """Decoder forward that appends the risk token and the fixed ``-ln 2`` mask columns."""

    def forward(self, *args, **kwargs):
        delta = self._risk_delta
        if delta is None:
            raise RuntimeError(
                "risk-injected decoder called outside its policy's forward(risk=...); call the "
                "policy, not the decoder"
            )
        base_forward = super().forward
        sig = inspect.signature(base_forward)
        names = list(sig.parameters)
        mem_name = "memory" if "memory" in names else names[1]
        bound = sig.bind(*args, **kwargs)
        bound.apply_defaults()
        a = bound.arguments
        tgt, memory = a[names[0]], a[mem_name]
        bf = self._risk_batch_first
        mem = memory if bf else memory.transpose(0, 1)  # (B, S, D)
        b, s, d = mem.shape
        idx = self._risk_state_index % s
        if delta.shape[0] not in (1, b):
            raise ValueError(f"risk must have one value per sample (B = {b}), got {delta.shape[0]}")
        risk_token = mem[:, idx] + delta.to(mem.dtype).expand(b, d)  # (B, D)
        mem = torch.cat([mem, risk_token[:, None]], dim=1)  # (B, S+1, D)
        a[mem_name] = mem if bf else mem.transpose(0, 1)
        t = tgt.shape[1] if bf else tgt.shape[0]
        a["memory_mask"] = _extend_mask(a.get("memory_mask"), t, s, idx, mem.dtype, mem.device)
        kpm = a.get("memory_key_padding_mask")
        if kpm is not None:
            if kpm.dtype == torch.bool:  # same mask type as the float memory_mask
                kpm = torch.zeros(kpm.shape, dtype=mem.dtype, device=mem.device).masked_fill(
                    kpm, float("-inf")
                )
            a["memory_key_padding_mask"] = torch.cat([kpm, kpm[:, idx : idx + 1]], dim=1)
        return base_forward(*bound.args, **bound.kwargs)


def _extend_mask(mask, t: int, s: int, idx: int, dtype, device) -> torch.Tensor:
    """Float additive mask over S+1 memory columns with ``-ln 2`` on (state, risk)."""
    if mask is None:
        mask = torch.zeros(t, s, dtype=dtype, device=device)  # (T, S)
    elif mask.dtype == torch.bool:
        mask = torch.zeros(mask.shape, dtype=dtype, device=device).masked_fill(mask, float("-inf"))
    else:
        mask = mask.to(dtype)
    mask = torch.cat([mask, mask[..., idx : idx + 1]], dim=-1)  # (..., T, S+1)
    bias = torch.zeros(s + 1, dtype=dtype, device=device)
    bias[idx] = LOG_HALF
    bias[s] = LOG_HALF
    return mask + bias
