"""Export a `VLAADScorer` to one ONNX graph: uint8 frames in, collision logit and probability out.

    from vlaad_plugin.export.onnx import export_onnx
    export_onnx(scorer, "scorer.onnx")                       # fp32, opset 18, frames S x S
    export_onnx(scorer, "scorer.int8.onnx", int8=True)       # + int8 dynamic quantisation

The graph (see `_format`) takes `frames (B, K, H, W, 3)` uint8 with a dynamic batch axis B and the
frame size fixed at export time (`frame_size`, default the backbone's S x S). Preprocessing is in
the graph. The checkpoint's config, threshold and provenance go into `metadata_props`.

The preprocessing and the backbone are exported separately with torch's dynamo exporter (opset 18:
antialiased bilinear resize needs `Resize(antialias=1)`) and joined at fixed tensor names, so a
runtime can cut the graph there and keep RiskToken's per-frame preprocessing cache.
"""

from __future__ import annotations

import copy
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write
from .._version import __version__
from ._format import (
    FORMAT,
    FORMAT_VERSION,
    FRAMES_FLAT,
    INPUT,
    LOGIT,
    META,
    OPSET,
    PIXEL_VALUES,
    PIXELS_FLAT,
    PROBABILITY,
)
from .runtime import read_metadata

__all__ = ["export_onnx", "quantize_int8", "parse_frame_size"]

# What `export_onnx` calls on a scorer (a `VLAADScorer`).
_SCORER_SURFACE = ("pixel_values", "logits_from_pixels", "predict_proba", "cpu", "eval", "train")
_MAX_INLINE_BYTES = 1_800_000_000  # protobuf's 2 GiB limit, with a margin: beyond it, external data


def parse_frame_size(value: Any, image_size: int) -> tuple[int, int]:
    """`None` → (S, S); an int → square; "HxW" or (H, W) → (H, W). Raises ValueError otherwise."""
    if value is None:
        return (int(image_size), int(image_size))
    if isinstance(value, str):
        parts = value.lower().replace("×", "x").split("x")
        try:
            value = tuple(int(p) for p in parts) if len(parts) == 2 else int(value)
        except ValueError:
            raise ValueError(
                f"frame_size must be 'HxW' (e.g. '128x128') or an int, got {value!r}"
            ) from None
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value, value)
    if (
        not isinstance(value, tuple | list)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)
    ):
        raise ValueError(f"frame_size must be (H, W) with ints >= 1, got {value!r}")
    return (int(value[0]), int(value[1]))


def _export_module(module, example, input_name: str, output_name: str, dim_name: str, opset: int):
    """torch.onnx dynamo export of `module(example)` with a dynamic axis 0 → ModelProto."""
    import torch  # import-time cost: importing `vlaad_plugin.export` never loads torch

    dim = torch.export.Dim(dim_name, min=1, max=1 << 20)
    program = torch.onnx.export(
        module,
        (example,),
        dynamo=True,
        opset_version=opset,
        input_names=[input_name],
        output_names=[output_name],
        dynamic_shapes=({0: dim},),
        external_data=False,
        optimize=True,
        verbose=False,
    )
    return program.model_proto


def _prefix_graph(graph, prefix: str, keep: set[str]) -> None:
    """Rename every value (and node) of `graph` except `keep` with `prefix`, in place."""

    def rename(name: str) -> str:
        return name if (not name or name in keep) else prefix + name

    for node in graph.node:
        node.name = prefix + node.name
        node.input[:] = [rename(n) for n in node.input]
        node.output[:] = [rename(n) for n in node.output]
    for init in graph.initializer:
        init.name = rename(init.name)
    for info in graph.value_info:
        info.name = rename(info.name)


def _compose(pre, pix, num_frames: int, frame_size: tuple[int, int], image_size: int):
    """Join the preprocessing and backbone models at the fixed names into the uint8 graph."""
    import onnx  # optional extra (onnx)
    from onnx import TensorProto, helper, numpy_helper

    pre_opsets = {o.domain: o.version for o in pre.opset_import}
    pix_opsets = {o.domain: o.version for o in pix.opset_import}
    if any(pix_opsets.get(d, v) != v for d, v in pre_opsets.items()):
        raise RuntimeError(f"opsets differ: preprocessing {pre_opsets}, backbone {pix_opsets}")
    if pre.functions or pix.functions:  # the dynamo exporter inlines them; we join flat graphs
        raise RuntimeError("exported graphs contain local functions; cannot compose them")
    height, width = frame_size
    _prefix_graph(pre.graph, "vlaad_pre/", {FRAMES_FLAT, PIXELS_FLAT})
    shape_in = numpy_helper.from_array(
        np.array([-1, height, width, 3], dtype=np.int64), "vlaad/frames_flat_shape"
    )
    shape_mid = numpy_helper.from_array(
        np.array([-1, num_frames, 3, image_size, image_size], dtype=np.int64),
        "vlaad/pixel_values_shape",
    )
    nodes = [
        helper.make_node(
            "Reshape", [INPUT, shape_in.name], [FRAMES_FLAT], name="vlaad/flatten_frames"
        ),
        *pre.graph.node,
        helper.make_node(
            "Reshape", [PIXELS_FLAT, shape_mid.name], [PIXEL_VALUES], name="vlaad/group_frames"
        ),
        *pix.graph.node,
        helper.make_node("Sigmoid", [LOGIT], [PROBABILITY], name="vlaad/probability"),
    ]
    graph = helper.make_graph(
        nodes,
        "vlaad_scorer",
        inputs=[
            helper.make_tensor_value_info(
                INPUT, TensorProto.UINT8, ["batch", num_frames, height, width, 3]
            )
        ],
        outputs=[
            helper.make_tensor_value_info(LOGIT, TensorProto.FLOAT, ["batch"]),
            helper.make_tensor_value_info(PROBABILITY, TensorProto.FLOAT, ["batch"]),
        ],
        initializer=[shape_in, shape_mid, *pre.graph.initializer, *pix.graph.initializer],
        value_info=[*pre.graph.value_info, *pix.graph.value_info],
    )
    opsets = {**pre_opsets, **pix_opsets}
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid(d, v) for d, v in sorted(opsets.items())]
    )
    model.ir_version = pix.ir_version
    model.producer_name = "vlaad-plugin"
    return onnx.shape_inference.infer_shapes(model) if model.ByteSize() < (1 << 30) else model


def _set_metadata(model, entries: dict[str, str]) -> None:
    keep = [p for p in model.metadata_props if p.key not in entries]
    del model.metadata_props[:]
    for prop in keep:
        model.metadata_props.add(key=prop.key, value=prop.value)
    for key, value in entries.items():
        model.metadata_props.add(key=key, value=value)


def _save_atomic(model, path: Path) -> None:
    """Write `model` to `path` atomically (`vlaad_plugin._io`; external data only past 1.8 GB)."""
    import onnx  # optional extra (onnx)

    def write(tmp: Path) -> None:
        if model.ByteSize() > _MAX_INLINE_BYTES:
            onnx.save_model(
                model,
                str(tmp),
                save_as_external_data=True,
                all_tensors_to_one_file=True,
                location=f"{path.name}.data",
            )
        else:
            onnx.save_model(model, str(tmp))

    atomic_write(path, write)


def _check(model, path: Path) -> None:
    import onnx  # optional extra (onnx)

    if model.ByteSize() > _MAX_INLINE_BYTES:
        onnx.checker.check_model(str(path))
    else:
        onnx.checker.check_model(model)


def export_onnx(
    scorer,
    path: str | Path,
    *,
    frame_size: Any = None,
    int8: bool = False,
    opset: int = OPSET,
    check: bool = True,
) -> Path:
    """Export `scorer` to `path` (one self-contained `.onnx` file up to 1.8 GB).

    Args:
        scorer: a `VLAADScorer` (any device; exported from a CPU copy in eval mode).
        path: the output file.
        frame_size: the camera frame size the graph accepts: None (the backbone's S x S), an int
            (square), "HxW" or (H, W). Frames are resized and centre-cropped inside the graph.
        int8: quantise the weights to int8 (ONNX Runtime dynamic quantisation, per channel).
        opset: ONNX opset; >= 18 (antialiased Resize).
        check: run `onnx.checker.check_model` on the result.

    Returns:
        The path written.
    """
    # Duck-typed, not isinstance: export sits above the core and `VLAADScorer.export_onnx` calls
    # this function, so importing `vlaad_plugin.scorer` here would close an import cycle.
    if not all(callable(getattr(scorer, n, None)) for n in _SCORER_SURFACE):
        raise TypeError(f"scorer must be a VLAADScorer, got {type(scorer).__name__}")
    if isinstance(opset, bool) or not isinstance(opset, int) or opset < OPSET:
        raise ValueError(
            f"opset must be an int >= {OPSET} (antialiased Resize needs opset 18), got {opset!r}"
        )
    size = scorer.config.image_size
    height, width = parse_frame_size(frame_size, size)
    num_frames = scorer.num_frames
    path = Path(path)
    if path.suffix != ".onnx":
        raise ValueError(f"path must end in .onnx, got {str(path)!r}")

    model_cpu = scorer if scorer.device.type == "cpu" else copy.deepcopy(scorer).cpu()
    model = _export_graph(model_cpu, (height, width), size, num_frames, opset)
    meta = _metadata(scorer, (height, width), size, num_frames, opset)
    _set_metadata(model, meta)
    if int8:
        model = _quantize_model(model, path.parent)
        _set_metadata(model, {META["quantization"]: "int8-dynamic"})
    if check:
        _check(model, path)
    _save_atomic(model, path)
    return path


def _export_graph(model_cpu, frame_hw: tuple[int, int], size: int, num_frames: int, opset: int):
    """The uint8 graph of a CPU scorer: preprocessing and backbone exported apart (in eval mode,
    the scorer's mode restored after), then joined at the fixed names."""
    import torch  # import-time cost: importing `vlaad_plugin.export` never loads torch

    class _Preprocess(torch.nn.Module):
        def __init__(self, owner) -> None:
            super().__init__()
            self.owner = owner

        def forward(self, frames_flat: torch.Tensor) -> torch.Tensor:
            return self.owner.pixel_values(frames_flat)  # (N, H, W, 3) -> (N, 3, S, S)

    class _Backbone(torch.nn.Module):
        def __init__(self, owner) -> None:
            super().__init__()
            self.owner = owner

        def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
            return self.owner.logits_from_pixels(pixel_values)  # (B, K, 3, S, S) -> (B,)

    was_training = model_cpu.training
    model_cpu.eval()
    try:
        frames = torch.zeros((2, *frame_hw, 3), dtype=torch.uint8)  # (N, H, W, 3)
        pixels = torch.zeros((2, num_frames, 3, size, size))  # (B, K, 3, S, S)
        pre = _export_module(
            _Preprocess(model_cpu).eval(), frames, FRAMES_FLAT, PIXELS_FLAT, "N", opset
        )
        pix = _export_module(_Backbone(model_cpu).eval(), pixels, PIXEL_VALUES, LOGIT, "B", opset)
    finally:
        model_cpu.train(was_training)
    return _compose(pre, pix, num_frames, frame_hw, size)


def _metadata(scorer, frame_hw: tuple[int, int], size: int, num_frames: int, opset: int):
    """``metadata_props`` of the exported model: format, config, threshold, sizes, provenance."""
    import onnx  # optional extra (onnx)
    import torch  # import-time cost: importing `vlaad_plugin.export` never loads torch

    height, width = frame_hw
    provenance = dict(scorer.provenance)
    provenance["export"] = {
        "exporter": f"torch.onnx dynamo (torch {torch.__version__}, onnx {onnx.__version__})",
        "opset": opset,
        "frame_size": [height, width],
    }
    entries = {
        META["format"]: FORMAT,
        META["format_version"]: str(FORMAT_VERSION),
        META["version"]: __version__,
        META["config"]: json.dumps(scorer.config.to_dict()),
        META["threshold"]: repr(float(scorer.threshold)),
        META["num_frames"]: str(num_frames),
        META["frame_height"]: str(height),
        META["frame_width"]: str(width),
        META["image_size"]: str(size),
        META["opset"]: str(opset),
        META["quantization"]: "none",
        META["provenance"]: json.dumps(provenance, default=str),
    }
    if getattr(scorer, "frame_stats", None) is not None:  # RiskToken's foreign-frame check
        entries[META["frame_stats"]] = json.dumps(scorer.frame_stats.to_dict())
    return entries


def _quantize_model(model, workdir: Path):
    """int8 dynamic quantisation (per channel, MatMul/Gemm weights) of a ModelProto."""
    import onnx  # optional extra (onnx, onnxruntime)
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory(dir=workdir, prefix=".vlaad-int8-") as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        big = model.ByteSize() > _MAX_INLINE_BYTES
        onnx.save_model(model, str(src), save_as_external_data=big)
        quantize_dynamic(
            str(src),
            str(dst),
            op_types_to_quantize=["MatMul", "Gemm"],
            per_channel=True,
            weight_type=QuantType.QInt8,
            use_external_data_format=big,
        )
        quantized = onnx.load(str(dst))
    meta = {p.key: p.value for p in model.metadata_props}
    _set_metadata(quantized, meta)
    return quantized


def quantize_int8(src: str | Path, dst: str | Path, *, check: bool = True) -> Path:
    """int8-quantise an exported fp32 VLAAD model file `src` into `dst` (metadata kept)."""
    import onnx  # optional extra (onnx)

    src, dst = Path(src), Path(dst)
    meta = read_metadata(src)  # raises a clear error for corrupt / foreign files
    if meta.get(META["quantization"], "none") != "none":
        raise ValueError(f"{src} is already quantised ({meta[META['quantization']]})")
    model = _quantize_model(onnx.load(str(src)), dst.parent)
    _set_metadata(model, {META["quantization"]: "int8-dynamic"})
    if check:
        _check(model, dst)
    _save_atomic(model, dst)
    return dst
