"""ONNX export: checker, signature, metadata, ORT == torch, int8 cost, CLI, bad files, no torch."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
from vlaad_plugin.cli import main as vlaad_main
from vlaad_plugin.export import FORMAT, OPSET
from vlaad_plugin.export.onnx import export_onnx, parse_frame_size
from vlaad_plugin.export.runtime import OnnxScorer, OnnxTokenBackend, read_metadata

SIZE = 16  # the shared export takes 16 x 16 frames (upscaled inside the graph to 64 px)
PARITY = 1e-4  # max abs difference of probabilities, ORT fp32 vs torch (the bound)


def tiny_onnx(tmp_path_factory, torch_scorer) -> Path:
    """Same cache as tests/test_token.py: the tiny seed-0 scorer exported once per session."""
    path = tmp_path_factory.getbasetemp() / "vlaad-onnx-cache" / f"tiny_seed0_{SIZE}px.onnx"
    if not path.is_file():
        torch_scorer.export_onnx(path, frame_size=SIZE)
    return path


@pytest.fixture(scope="module")
def scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0).eval()


@pytest.fixture(scope="module")
def onnx_path(tmp_path_factory, scorer):
    return tiny_onnx(tmp_path_factory, scorer)


@pytest.fixture(scope="module")
def ort_scorer(onnx_path):
    return OnnxScorer(onnx_path, intra_op_num_threads=1)


def road_clips(batch: int, seed: int, size: int = SIZE) -> np.ndarray:
    """Smooth, real-looking top-down clips: grey road, lane marks, cars moving between frames."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    clips = np.empty((batch, 8, size, size, 3), np.float64)
    for b in range(batch):
        grass = np.stack([0.2 + 0.1 * y, 0.5 + 0.1 * x, 0.2 + 0 * x], -1)
        road = (np.abs(x - 0.5) < 0.3)[..., None]
        base = np.where(road, 0.4 + 0.05 * np.sin(6 * y)[..., None], grass)
        base[(np.abs(x - 0.5) < 0.02) & (np.sin(20 * y) > 0)] = 0.95  # dashed centre line
        cars = rng.uniform(0.25, 0.75, (3, 2))
        velocity = rng.uniform(-0.04, 0.04, (3, 2))
        colours = rng.uniform(0, 1, (3, 3))
        for t in range(8):
            frame = base.copy()
            for car, v, colour in zip(cars, velocity, colours, strict=True):
                cy, cx = car + t * v
                frame[(np.abs(y - cy) < 0.08) & (np.abs(x - cx) < 0.04)] = colour
            clips[b, t] = frame
    return (clips * 255).round().clip(0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- the file


def test_checker_passes_and_signature_is_uint8_frames_with_dynamic_batch(onnx_path):
    model = onnx.load(str(onnx_path))
    onnx.checker.check_model(model, full_check=True)
    (inp,) = model.graph.input
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert inp.name == "frames" and inp.type.tensor_type.elem_type == TensorProto.UINT8
    assert dims == ["batch", 8, SIZE, SIZE, 3]
    assert [o.name for o in model.graph.output] == ["logit", "probability"]
    assert {o.domain: o.version for o in model.opset_import}[""] == OPSET == 18


def test_metadata_carries_config_threshold_and_provenance(onnx_path, scorer):
    meta = read_metadata(onnx_path)
    assert meta["vlaad.format"] == FORMAT and meta["vlaad.format_version"] == "1"
    assert json.loads(meta["vlaad.config"]) == json.loads(json.dumps(scorer.config.to_dict()))
    assert float(meta["vlaad.threshold"]) == scorer.threshold
    assert (meta["vlaad.num_frames"], meta["vlaad.frame_height"]) == ("8", str(SIZE))
    assert meta["vlaad.quantization"] == "none"
    assert json.loads(meta["vlaad.provenance"])["export"]["opset"] == OPSET


# ---------------------------------------------------------------------------- parity


@settings(max_examples=6, deadline=None)
@given(batch=st.integers(1, 4), seed=st.integers(0, 2**31 - 1))
def test_ort_matches_torch_on_random_clips(scorer, ort_scorer, batch, seed):
    clips = np.random.default_rng(seed).integers(0, 256, (batch, 8, SIZE, SIZE, 3), np.uint8)
    expected = scorer.predict_proba(clips)
    got = ort_scorer.predict_proba(clips)
    assert got.shape == (batch,) and got.dtype == np.float32
    assert np.abs(got - expected).max() <= PARITY
    logits = scorer.score_clips(clips).numpy()
    assert np.abs(ort_scorer.score_clips(clips) - logits).max() <= 1e-3


def test_ort_matches_torch_on_road_clips(scorer, ort_scorer):
    clips = road_clips(4, seed=1)
    assert clips.std(axis=(2, 3, 4)).min() > 5  # not constant frames
    assert np.abs(ort_scorer.predict_proba(clips) - scorer.predict_proba(clips)).max() <= PARITY


def test_folded_wide_frames_export_matches_torch(tmp_path):
    folded = VLAADScorer(ScorerConfig.tiny(wide_frames="fold"), seed=0).eval()
    folded.export_onnx(tmp_path / "fold.onnx", frame_size="16x64")  # a 4:1 strip, folded 2 rows
    ort = OnnxScorer(tmp_path / "fold.onnx", intra_op_num_threads=1)
    clips = np.random.default_rng(3).integers(0, 256, (3, 8, 16, 64, 3), np.uint8)
    assert np.abs(ort.predict_proba(clips) - folded.predict_proba(clips)).max() <= PARITY
    assert (
        json.loads(read_metadata(tmp_path / "fold.onnx")["vlaad.config"])["wide_frames"] == "fold"
    )


def test_onnx_token_matches_torch_token_on_streams(scorer, onnx_path):
    frames = road_clips(3, seed=2).transpose(1, 0, 2, 3, 4)  # (ticks=8, streams=3, H, W, 3)
    frames = np.concatenate([frames, frames[::-1]])  # 16 ticks
    ours = RiskToken.from_onnx(onnx_path, frame_stride=2, intra_op_num_threads=1)
    reference = RiskToken(scorer, frame_stride=2)
    diffs = [np.abs(ours.step(f) - reference.step(f)).max() for f in frames]
    assert max(diffs) <= PARITY
    assert ours.stats == reference.stats
    assert ours.buffer_size == 8  # from the model


def test_runtime_imports_and_runs_without_torch(onnx_path):
    code = (
        "import sys, numpy as np\n"
        "from vlaad_plugin import RiskToken\n"
        "import vlaad_plugin.export, vlaad_plugin.export.runtime\n"
        f"token = RiskToken.from_onnx({str(onnx_path)!r}, frame_stride=5)\n"
        f"p = token.step(np.zeros((2, {SIZE}, {SIZE}, 3), np.uint8))\n"
        "assert p.shape == (2,)\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


# ---------------------------------------------------------------------------- CLI and int8


def test_cli_exports_checkpoint_int8_with_metadata(tmp_path, capsys):
    source = VLAADScorer(ScorerConfig.tiny(), seed=3).eval()
    source.threshold = 0.37
    source.provenance = {"seed": 3, "data": "unit-test"}
    source.save_pretrained(tmp_path / "run")
    out = tmp_path / "scorer.int8.onnx"
    code = vlaad_main(
        ["export", str(tmp_path / "run"), str(out), "--int8", "--frame-size", "24x32"]
    )
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "frames uint8 (batch, 8, 24, 32, 3)" in printed and "int8 cost" in printed
    meta = read_metadata(out)
    assert meta["vlaad.quantization"] == "int8-dynamic"
    assert float(meta["vlaad.threshold"]) == 0.37
    assert json.loads(meta["vlaad.provenance"])["data"] == "unit-test"
    onnx.checker.check_model(str(out))
    model = onnx.load(str(out))
    assert any(n.op_type == "MatMulInteger" for n in model.graph.node)  # really quantised
    int8 = OnnxScorer(out, intra_op_num_threads=1)
    assert int8.threshold == 0.37 and int8.frame_size == (24, 32)
    clips = road_clips(4, seed=4, size=32)[:, :, :24]  # (4, 8, 24, 32, 3): non-square frames
    cost = np.abs(int8.predict_proba(clips) - source.predict_proba(clips)).max()
    assert 0 < cost <= 0.05  # int8's accuracy cost on the tiny random scorer (measured ~1e-3)
    token = RiskToken.from_onnx(out, frame_stride=1, intra_op_num_threads=1)
    assert np.isfinite(token.step(clips[:, 0])).all()


def test_cli_reports_a_directory_that_is_no_checkpoint(tmp_path, capsys):
    assert vlaad_main(["export", str(tmp_path), str(tmp_path / "x.onnx")]) == 2
    assert "has no config.json" in capsys.readouterr().err


def test_export_argument_errors(scorer, tmp_path):
    with pytest.raises(TypeError, match="scorer must be a VLAADScorer, got str"):
        export_onnx("model", tmp_path / "x.onnx")
    with pytest.raises(ValueError, match="opset must be an int >= 18.*got 17"):
        scorer.export_onnx(tmp_path / "x.onnx", opset=17)
    with pytest.raises(ValueError, match=r"path must end in \.onnx, got"):
        scorer.export_onnx(tmp_path / "x.pt")
    with pytest.raises(ValueError, match="frame_size must be 'HxW'"):
        scorer.export_onnx(tmp_path / "x.onnx", frame_size="wide")
    assert not list(tmp_path.iterdir())  # nothing written


def test_parse_frame_size():
    assert parse_frame_size(None, 64) == (64, 64)
    assert parse_frame_size(96, 64) == (96, 96)
    assert parse_frame_size("24x32", 64) == (24, 32)
    assert parse_frame_size((10, 12), 64) == (10, 12)
    with pytest.raises(
        ValueError, match=r"frame_size must be \(H, W\) with ints >= 1, got \(0, 4\)"
    ):
        parse_frame_size((0, 4), 64)


# ---------------------------------------------------------------------------- bad files / inputs


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no ONNX model at"):
        OnnxScorer(tmp_path / "absent.onnx")


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_corrupt_file_is_a_clear_error(onnx_path, tmp_path, damage):
    data = onnx_path.read_bytes()
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"\x8f\xff" * 500)
    with pytest.raises(ValueError, match="is not a readable ONNX model|is a foreign ONNX model"):
        RiskToken.from_onnx(bad)


def test_foreign_onnx_model_is_refused(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [x])
    graph.output[0].name = "y"
    path = tmp_path / "relu.onnx"
    onnx.save(helper.make_model(graph), str(path))
    with pytest.raises(ValueError, match=r"relu\.onnx is a foreign ONNX model: expected metadata"):
        OnnxTokenBackend(path)


def _edited(onnx_path, tmp_path, edit) -> Path:
    model = onnx.load(str(onnx_path))
    edit(model)
    path = tmp_path / "edited.onnx"
    onnx.save(model, str(path))
    return path


def test_wrong_input_signature_names_the_mismatch(onnx_path, tmp_path):
    def to_float(model):
        model.graph.input[0].type.tensor_type.elem_type = TensorProto.FLOAT

    def to_32px(model):
        model.graph.input[0].type.tensor_type.shape.dim[2].dim_value = 32

    for edit, got in (
        (to_float, r"frames: float \('batch', 8, 16, 16, 3\)"),
        (to_32px, "32, 16, 3"),
    ):
        with pytest.raises(
            ValueError,
            match=r"input signature mismatch: expected frames: uint8 \(batch, 8, 16, 16, 3\).*"
            + got,
        ):
            OnnxScorer(_edited(onnx_path, tmp_path, edit))

    def rename(model):
        model.graph.input[0].name = "video"

    with pytest.raises(ValueError, match="expected one input frames: uint8.*got video: uint8"):
        OnnxTokenBackend(_edited(onnx_path, tmp_path, rename))


def test_wrong_frame_size_and_clip_length(ort_scorer, onnx_path):
    with pytest.raises(ValueError, match=r"clips must be 16x16 .* got 20x16 .* --frame-size 20x16"):
        ort_scorer.predict_proba(np.zeros((1, 8, 20, SIZE, 3), np.uint8))
    with pytest.raises(ValueError, match="clips must have exactly 8 frames per clip.*got 4"):
        ort_scorer.score_clips(np.zeros((1, 4, SIZE, SIZE, 3), np.uint8))
    with pytest.raises(TypeError, match=r"got float32 in \[0, 1\] — already normalised\?"):
        ort_scorer.score_clips(np.zeros((1, 8, SIZE, SIZE, 3), np.float32))
    token = RiskToken.from_onnx(onnx_path, frame_stride=5)
    with pytest.raises(ValueError, match=r"frames must be 16x16 \(H x W, the frame size"):
        token.step(np.zeros((2, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"got 32x16 in shape \(1, 32, 16, 3\)"):
        token.backend.check_frames(np.zeros((1, 32, SIZE, 3), np.uint8))
    with pytest.raises(ValueError, match=r"intra_op_num_threads must be an int >= 0"):
        OnnxScorer(onnx_path, intra_op_num_threads=-1)
    with pytest.raises(TypeError, match="unexpected keyword argument 'threads'"):
        RiskToken.from_onnx(onnx_path, threads=2)


def test_torch_tensors_are_accepted(ort_scorer, scorer):
    clips = torch.from_numpy(road_clips(1, seed=7))
    assert abs(ort_scorer.predict_proba(clips)[0] - scorer.predict_proba(clips)[0]) <= PARITY


def test_graph_that_cannot_be_cut_is_refused(onnx_path, tmp_path):
    def leak_frames_into_logit(model):  # the backbone part now also reads the raw frames
        (node,) = [n for n in model.graph.node if "logit" in n.output]
        node.output[:] = ["logit_raw"]
        model.graph.node.extend(
            [
                helper.make_node("Cast", ["frames_flat"], ["ff"], to=TensorProto.FLOAT),
                helper.make_node("Sum", ["logit_raw", "ff"], ["logit"]),
            ]
        )

    with pytest.raises(
        ValueError, match=r"cannot cut the graph between 'pixel_values' and 'logit'.*'frames'"
    ):
        OnnxTokenBackend(_edited(onnx_path, tmp_path, leak_frames_into_logit))
