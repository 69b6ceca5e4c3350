"""The VLAAD ONNX file format: tensor names and metadata keys (numpy/stdlib only, no torch).

An exported scorer is one ONNX graph::

    frames (B, K, H, W, 3) uint8
      -> Reshape -> frames_flat (B*K, H, W, 3) uint8
      -> preprocessing (resize, crop, normalise) -> pixels_flat (B*K, 3, S, S) float32
      -> Reshape -> pixel_values (B, K, 3, S, S) float32
      -> X-CLIP video encoder, adapter f_p, detector f_D -> logit (B,) float32
      -> Sigmoid -> probability (B,) float32

The three inner names are fixed, so a runtime can cut the graph at them: RiskToken runs the
preprocessing part once per new frame and the backbone part once per changed window.
"""

from __future__ import annotations

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "OPSET",
    "INPUT",
    "FRAMES_FLAT",
    "PIXELS_FLAT",
    "PIXEL_VALUES",
    "LOGIT",
    "PROBABILITY",
    "META",
]

FORMAT = "vlaad-onnx-scorer"
FORMAT_VERSION = 1
OPSET = 18  # the first opset with Resize(antialias=1), which the preprocessing needs

INPUT = "frames"
FRAMES_FLAT = "frames_flat"
PIXELS_FLAT = "pixels_flat"
PIXEL_VALUES = "pixel_values"
LOGIT = "logit"
PROBABILITY = "probability"

# metadata_props keys (all values are strings; JSON where structured).
META = {
    "format": "vlaad.format",
    "format_version": "vlaad.format_version",
    "version": "vlaad.vlaad_plugin_version",
    "config": "vlaad.config",  # ScorerConfig.to_dict() as JSON
    "threshold": "vlaad.threshold",  # decision threshold on the probability
    "provenance": "vlaad.provenance",  # JSON: the checkpoint's provenance + export details
    "num_frames": "vlaad.num_frames",
    "frame_height": "vlaad.frame_height",
    "frame_width": "vlaad.frame_width",
    "image_size": "vlaad.image_size",
    "opset": "vlaad.opset",
    "quantization": "vlaad.quantization",  # "none" or "int8-dynamic"
    "frame_stats": "vlaad.frame_stats",  # JSON: the training frames (vlaad_plugin.frames), if any
}
