"""`vlaad export RUN_OR_CHECKPOINT_DIR|SHIPPED_NAME OUT.onnx [--int8] [--frame-size HxW]`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .. import pretrained
from ..rates import DEFAULT_RATES
from ._format import OPSET
from .onnx import export_onnx, parse_frame_size
from .runtime import OnnxScorer, read_metadata

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint",
        metavar="RUN_OR_CHECKPOINT_DIR",
        help="a `vlaad train` run directory, a VLAADScorer.save_pretrained directory or a "
        f"shipped scorer's name ({', '.join(pretrained.names()) or 'none shipped'})",
    )
    parser.add_argument("out", type=Path, metavar="OUT.onnx", help="the ONNX file to write")
    parser.add_argument(
        "--int8",
        action="store_true",
        help="int8 dynamic quantisation (per channel) with ONNX Runtime; prints its accuracy cost",
    )
    parser.add_argument(
        "--frame-size",
        default=None,
        metavar="HxW",
        help="camera frame size the graph accepts (default: the backbone's image size, square)",
    )
    parser.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")
    parser.add_argument("--no-check", action="store_true", help="skip onnx.checker")


def _int8_cost(scorer, path: Path, frame_size: tuple[int, int], clips: int = 8) -> float:
    """Max abs difference of probabilities, int8 ONNX vs the torch scorer, on random clips."""
    rng = np.random.default_rng(0)
    batch = rng.integers(0, 256, (clips, scorer.num_frames, *frame_size, 3), dtype=np.uint8)
    ours = OnnxScorer(path).predict_proba(batch)
    return float(np.abs(ours - scorer.predict_proba(batch)).max())


def run(args: argparse.Namespace) -> int:
    from ..scorer import VLAADScorer  # import-time cost (torch, transformers): not for --help

    try:
        directory = pretrained.resolve(args.checkpoint)
    except ValueError as err:
        print(f"vlaad export: {err}", file=sys.stderr)
        return 2
    if not (directory / "config.json").is_file():
        print(
            f"vlaad export: {directory} has no config.json; expected a `vlaad train` run directory "
            "or a scorer saved with VLAADScorer.save_pretrained",
            file=sys.stderr,
        )
        return 2
    try:
        scorer = VLAADScorer.from_pretrained(args.checkpoint)
        frame_size = parse_frame_size(args.frame_size, scorer.config.image_size)
        path = export_onnx(
            scorer,
            args.out,
            frame_size=frame_size,
            int8=args.int8,
            opset=args.opset,
            check=not args.no_check,
        )
    except ValueError as err:
        print(f"vlaad export: {err}", file=sys.stderr)
        return 2
    meta = read_metadata(path)
    size_mb = path.stat().st_size / 1e6
    print(
        f"wrote {path} ({size_mb:.1f} MB): frames uint8 (batch, {scorer.num_frames}, "
        f"{frame_size[0]}, {frame_size[1]}, 3) -> logit, probability; opset {args.opset}; "
        f"quantization {meta['vlaad.quantization']}; threshold {scorer.threshold:.4g}"
    )
    if args.int8:
        cost = _int8_cost(scorer, path, frame_size)
        print(f"int8 cost: max |p_int8 - p_torch| = {cost:.3g} on 8 random clips")
    stride = DEFAULT_RATES.frame_stride
    print(f"use it: RiskToken.from_onnx({str(path)!r}, frame_stride={stride})")
    return 0
