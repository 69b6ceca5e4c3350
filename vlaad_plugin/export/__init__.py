"""Deployment: ONNX export of a scorer and an ONNX Runtime backend for RiskToken.

    scorer.export_onnx("scorer.onnx")                      # or: vlaad export RUN_DIR scorer.onnx
    token = RiskToken.from_onnx("scorer.onnx", frame_stride=5)

Importing this package (and `runtime`) never imports torch; `export_onnx` imports it when called.
"""

from __future__ import annotations

from ._format import FORMAT, FORMAT_VERSION, OPSET

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "OPSET",
    "export_onnx",
    "quantize_int8",
    "OnnxScorer",
    "OnnxTokenBackend",
]


def __getattr__(name: str):
    # PEP 562 lazy attributes: the runtime pulls in onnxruntime, the exporter torch (when called).
    if name in ("export_onnx", "quantize_int8"):
        from . import onnx as _onnx_export

        return getattr(_onnx_export, name)
    if name in ("OnnxScorer", "OnnxTokenBackend"):
        from . import runtime

        return getattr(runtime, name)
    raise AttributeError(f"module 'vlaad_plugin.export' has no attribute {name!r}")
