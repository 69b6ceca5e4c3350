"""Run an exported VLAAD scorer with ONNX Runtime: numpy + onnxruntime + onnx, never torch.

    from vlaad_plugin import RiskToken
    token = RiskToken.from_onnx("scorer.onnx", frame_stride=5, intra_op_num_threads=2)
    p = token.step(frame)                       # (H, W, 3) uint8 -> float

    from vlaad_plugin.export.runtime import OnnxScorer
    scorer = OnnxScorer("scorer.onnx")
    probs = scorer.predict_proba(clips)         # (B, K, H, W, 3) uint8 -> (B,) float32

`OnnxScorer` runs the whole uint8 graph. `OnnxTokenBackend` (RiskToken's backend) cuts that graph at
its fixed inner tensor names (`_format`) into a preprocessing session, run once per new frame, and
a backbone session, run once per changed window — the same caches as the torch backend. The `onnx`
package (protobuf only) reads the file, its metadata and does the cut in memory; nothing is
written next to the model.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import check_uint8_frames, describe
from ..frames import FrameStats
from ._format import (
    FORMAT,
    FORMAT_VERSION,
    FRAMES_FLAT,
    INPUT,
    LOGIT,
    META,
    PIXEL_VALUES,
    PIXELS_FLAT,
    PROBABILITY,
)

__all__ = ["OnnxScorer", "OnnxTokenBackend", "read_metadata"]

_UINT8, _FLOAT = 2, 1  # onnx.TensorProto element types


def _load_model(path: str | Path, load_external_data: bool = True):
    """Read an ONNX file into a ModelProto, turning every failure into a clear error."""
    import onnx
    from google.protobuf.message import DecodeError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no ONNX model at {str(path)!r}")
    try:
        model = onnx.load(str(path), load_external_data=load_external_data)
    except (DecodeError, RuntimeError, ValueError, OSError) as err:
        raise ValueError(
            f"{path} is not a readable ONNX model ({type(err).__name__}: {err}); the file may be "
            "truncated or corrupt — re-export it with `vlaad export`"
        ) from err
    if not model.HasField("graph") or not len(model.graph.node):
        raise ValueError(
            f"{path} is not a readable ONNX model (no graph); the file may be corrupt or not ONNX"
        )
    return model


def _metadata(model, path: Path) -> dict[str, str]:
    meta = {p.key: p.value for p in model.metadata_props}
    found = meta.get(META["format"])
    if found != FORMAT:
        raise ValueError(
            f"{path} is a foreign ONNX model: expected metadata {META['format']}={FORMAT!r}, got "
            f"{found!r}; only models written by `vlaad export` / `VLAADScorer.export_onnx` carry "
            "the threshold, config and frame size RiskToken needs"
        )
    if meta.get(META["format_version"]) != str(FORMAT_VERSION):
        raise ValueError(
            f"{path}: unknown {META['format_version']} {meta.get(META['format_version'])!r}; this "
            f"runtime reads version {FORMAT_VERSION}"
        )
    missing = [
        k
        for k in ("num_frames", "frame_height", "frame_width", "image_size")
        if META[k] not in meta
    ]
    if missing:
        raise ValueError(f"{path}: metadata lacks {[META[k] for k in missing]}")
    return meta


def read_metadata(path: str | Path) -> dict[str, str]:
    """The `vlaad.*` metadata of an exported model (weights are not loaded)."""
    return _metadata(_load_model(path, load_external_data=False), Path(path))


def _dims(value_info) -> tuple[int, tuple[Any, ...]]:
    tensor = value_info.type.tensor_type
    dims = tuple(
        d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in tensor.shape.dim
    )
    return tensor.elem_type, dims


def _type_name(elem_type: int) -> str:
    from onnx import TensorProto

    return TensorProto.DataType.Name(elem_type).lower()


def _check_signature(model, meta: dict[str, str], path: Path) -> tuple[int, int, int, int]:
    """Check the graph's inputs/outputs against its metadata; return (K, H, W, S)."""
    k, h, w, s = (
        int(meta[META[n]]) for n in ("num_frames", "frame_height", "frame_width", "image_size")
    )
    expected = f"{INPUT}: uint8 (batch, {k}, {h}, {w}, 3)"
    inputs = [
        i for i in model.graph.input if i.name not in {x.name for x in model.graph.initializer}
    ]
    if len(inputs) != 1 or inputs[0].name != INPUT:
        got = ", ".join(f"{i.name}: {_type_name(_dims(i)[0])} {_dims(i)[1]}" for i in inputs)
        raise ValueError(
            f"{path}: input signature mismatch: expected one input {expected}, got {got or 'none'}"
        )
    elem, dims = _dims(inputs[0])
    if (
        elem != _UINT8
        or len(dims) != 5
        or tuple(dims[1:]) != (k, h, w, 3)
        or isinstance(dims[0], int)
    ):
        raise ValueError(
            f"{path}: input signature mismatch: expected {expected} (dynamic batch), got "
            f"{INPUT}: {_type_name(elem)} {dims}"
        )
    outputs = {o.name: _dims(o) for o in model.graph.output}
    for name in (LOGIT, PROBABILITY):
        if name not in outputs or outputs[name][0] != _FLOAT:
            got = {n: f"{_type_name(e)} {d}" for n, (e, d) in outputs.items()}
            raise ValueError(
                f"{path}: output signature mismatch: expected float32 outputs {LOGIT!r} and "
                f"{PROBABILITY!r} of shape (batch,), got {got}"
            )
    produced = {out for node in model.graph.node for out in node.output}
    absent = [n for n in (FRAMES_FLAT, PIXELS_FLAT, PIXEL_VALUES) if n not in produced]
    if absent:
        raise ValueError(f"{path}: graph lacks the inner tensors {absent} a VLAAD export has")
    return k, h, w, s


def _node_inputs(node) -> set[str]:
    """Every value a node reads, including outer-scope names used inside its subgraphs."""
    names = set(node.input)
    for attr in node.attribute:
        for graph in [attr.g, *attr.graphs] if (attr.HasField("g") or attr.graphs) else []:
            local = {i.name for i in graph.input} | {i.name for i in graph.initializer}
            local |= {o for inner in graph.node for o in inner.output}
            for inner in graph.node:
                names |= _node_inputs(inner) - local
    return names


def _needed(graph, target: str, stop: str) -> list[int]:
    """Indices of the nodes computing `target` from `stop` (and initializers), in graph order."""
    producer = {out: i for i, node in enumerate(graph.node) for out in node.output}
    needed, todo = set(), [target]
    while todo:
        name = todo.pop()
        if name == stop or name not in producer or producer[name] in needed:
            continue
        idx = producer[name]
        needed.add(idx)
        todo.extend(_node_inputs(graph.node[idx]))
    return sorted(needed)


def _cut(model, start: str, start_info, end: str, end_info, *, in_place: bool):
    """The sub-model computing `end` from `start` (a copy, or `model` itself reduced in place)."""
    from onnx import ModelProto

    graph = model.graph
    keep = _needed(graph, end, start)
    nodes = [graph.node[i] for i in keep]
    used = set().union(*(_node_inputs(n) for n in nodes)) if nodes else set()
    available = {start, ""} | {o for n in nodes for o in n.output}
    available |= {i.name for i in graph.initializer}
    loose = sorted(used - available)
    if loose or end not in available:
        raise ValueError(
            f"cannot cut the graph between {start!r} and {end!r}: it also reads {loose}; "
            "this file was not written by `vlaad export` or was edited"
        )
    target = model if in_place else ModelProto()
    if not in_place:
        target.ir_version = model.ir_version
        target.opset_import.extend(model.opset_import)
        target.graph.name = f"{graph.name}_{end}"
        target.graph.node.extend(nodes)
        target.graph.initializer.extend(i for i in graph.initializer if i.name in used)
    else:
        kept = [type(n)() for n in nodes]
        for copy_, node in zip(kept, nodes, strict=True):
            copy_.CopyFrom(node)
        del graph.node[:]
        graph.node.extend(kept)
        for i in reversed(range(len(graph.initializer))):  # in place: no copy of the weights
            if graph.initializer[i].name not in used:
                del graph.initializer[i]
        del graph.value_info[:]
    g = target.graph
    del g.input[:]
    del g.output[:]
    g.input.add().CopyFrom(start_info)
    g.output.add().CopyFrom(end_info)
    return target


def _value_info(name: str, elem_type: int, dims: list[Any]):
    from onnx import helper

    return helper.make_tensor_value_info(name, elem_type, dims)


def _session(model_or_path: Any, providers, session_options):
    import onnxruntime as ort

    data = model_or_path if isinstance(model_or_path, str) else model_or_path.SerializeToString()
    return ort.InferenceSession(data, sess_options=session_options, providers=providers)


def _options(
    intra_op_num_threads: int | None, inter_op_num_threads: int | None, session_options: Any
):
    import onnxruntime as ort

    options = session_options if session_options is not None else ort.SessionOptions()
    for name, value in (
        ("intra_op_num_threads", intra_op_num_threads),
        ("inter_op_num_threads", inter_op_num_threads),
    ):
        if value is not None:
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(
                    f"{name} must be an int >= 0 (0: ONNX Runtime's default), got {value!r}"
                )
            setattr(options, name, value)
    return options


class _Loaded:
    """Metadata, shapes and validation shared by `OnnxScorer` and `OnnxTokenBackend`."""

    def __init__(self, path: str | Path, load_external_data: bool) -> None:
        self.path = Path(path)
        self.model = _load_model(self.path, load_external_data)
        self.metadata = _metadata(self.model, self.path)
        self.num_frames, height, width, self.image_size = _check_signature(
            self.model, self.metadata, self.path
        )
        self.frame_size = (height, width)
        self.threshold = float(self.metadata.get(META["threshold"], "0.5"))
        self.config = json.loads(self.metadata.get(META["config"], "{}"))
        self.provenance = json.loads(self.metadata.get(META["provenance"], "{}"))
        self.quantization = self.metadata.get(META["quantization"], "none")
        stats = self.metadata.get(META["frame_stats"])
        try:  # None: exported before frame statistics were recorded (no foreign-frame check)
            self.frame_stats = FrameStats.from_dict(json.loads(stats)) if stats else None
        except (TypeError, ValueError) as err:
            raise ValueError(f"{self.path}: metadata {META['frame_stats']}: {err}") from err

    def describe(self, obj: Any) -> None:
        """Give ``obj`` (a scorer or backend over this file) the model's public facts."""
        obj._info = self
        for name in (
            "path", "metadata", "threshold", "num_frames", "frame_size", "image_size", "config",
            "provenance", "quantization", "frame_stats",
        ):  # fmt: skip
            setattr(obj, name, getattr(self, name))

    def check_frames(self, frames: np.ndarray, what: str, layout: str) -> None:
        if tuple(frames.shape[-3:-1]) != self.frame_size:
            h, w = self.frame_size
            got_h, got_w = frames.shape[-3:-1]
            raise ValueError(
                f"{what} must be {h}x{w} (H x W, the frame size {self.path.name} was exported "
                f"for), got {got_h}x{got_w} in shape {tuple(frames.shape)} {layout}; resize the "
                f"camera frames or re-export with `vlaad export --frame-size {got_h}x{got_w}`"
            )


class OnnxScorer:
    """The whole exported graph: `(B, K, H, W, 3)` uint8 clips → logits / probabilities.

    Args:
        path: a `.onnx` file written by `vlaad export` / `VLAADScorer.export_onnx`.
        providers: ONNX Runtime execution providers (default: CPU).
        intra_op_num_threads / inter_op_num_threads: ONNX Runtime thread pools (None: default).
        session_options: an `onnxruntime.SessionOptions` to start from.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        providers: list[Any] | None = None,
        intra_op_num_threads: int | None = None,
        inter_op_num_threads: int | None = None,
        session_options: Any = None,
    ) -> None:
        info = _Loaded(path, load_external_data=False)
        del info.model  # the session reads the file itself
        info.describe(self)
        self.session = _session(
            str(info.path),
            providers or ["CPUExecutionProvider"],
            _options(intra_op_num_threads, inter_op_num_threads, session_options),
        )

    def _clips(self, clips: Any) -> np.ndarray:
        check_uint8_frames(clips, (5,), "clips", "(B, K, H, W, 3)")
        clips = np.ascontiguousarray(
            clips.detach().cpu().numpy() if hasattr(clips, "detach") else clips
        )
        if clips.shape[1] != self.num_frames:
            raise ValueError(
                f"clips must have exactly {self.num_frames} frames per clip (the model's "
                f"num_frames), got {clips.shape[1]} in {describe(clips)}"
            )
        self._info.check_frames(clips, "clips", "(B, K, H, W, 3)")
        return clips

    def score_clips(self, clips: Any) -> np.ndarray:
        """`(B, K, H, W, 3)` uint8 → collision logits `(B,)` float32."""
        return self.session.run([LOGIT], {INPUT: self._clips(clips)})[0]

    def predict_proba(self, clips: Any) -> np.ndarray:
        """`(B, K, H, W, 3)` uint8 → collision probabilities `(B,)` float32."""
        return self.session.run([PROBABILITY], {INPUT: self._clips(clips)})[0]


class OnnxTokenBackend:
    """RiskToken's ONNX Runtime backend (the protocol of `vlaad_plugin._torch_backend`).

    `prepare` runs the preprocessing part of the graph on each new frame once; the ring buffer holds
    float32 pixels `(K, 3, S, S)` per stream; `score` runs the backbone part on changed windows.

    Args:
        path: a `.onnx` file written by `vlaad export` / `VLAADScorer.export_onnx`.
        providers, intra_op_num_threads, inter_op_num_threads, session_options: as `OnnxScorer`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        providers: list[Any] | None = None,
        intra_op_num_threads: int | None = None,
        inter_op_num_threads: int | None = None,
        session_options: Any = None,
    ) -> None:
        info = _Loaded(path, load_external_data=True)
        info.describe(self)
        h, w = info.frame_size
        s, k = info.image_size, info.num_frames
        frames_info = _value_info(FRAMES_FLAT, _UINT8, ["n", h, w, 3])
        pixels_info = _value_info(PIXELS_FLAT, _FLOAT, ["n", 3, s, s])
        values_info = _value_info(PIXEL_VALUES, _FLOAT, ["batch", k, 3, s, s])
        logit_info = _value_info(LOGIT, _FLOAT, ["batch"])
        model = info.model
        del info.model
        pre = _cut(model, FRAMES_FLAT, frames_info, PIXELS_FLAT, pixels_info, in_place=False)
        backbone = _cut(model, PIXEL_VALUES, values_info, LOGIT, logit_info, in_place=True)
        providers = providers or ["CPUExecutionProvider"]
        options = _options(intra_op_num_threads, inter_op_num_threads, session_options)
        self._pre = _session(pre, providers, options)
        self._backbone = _session(backbone, providers, options)

    def check_frames(self, frames: np.ndarray) -> None:
        """Raise ValueError unless `(N, H, W, 3)` frames have the size the graph was exported for."""
        self._info.check_frames(frames, "frames", "(N, H, W, 3)")

    def prepare(self, frames: np.ndarray) -> np.ndarray:
        """`(M, H, W, 3)` uint8 → `(M, 3, S, S)` float32 pixels."""
        self.check_frames(frames)
        return self._pre.run([PIXELS_FLAT], {FRAMES_FLAT: np.ascontiguousarray(frames)})[0]

    @staticmethod
    def zeros(shape: tuple[int, ...], like: np.ndarray) -> np.ndarray:
        return np.zeros(shape, dtype=like.dtype)

    @staticmethod
    def index(array: np.ndarray) -> np.ndarray:
        return array

    def score(self, windows: np.ndarray) -> np.ndarray:
        """`(B, K, 3, S, S)` float32 pixels → float64 logits `(B,)`."""
        feed = {PIXEL_VALUES: np.ascontiguousarray(windows, dtype=np.float32)}
        return self._backbone.run([LOGIT], feed)[0].astype(np.float64)
