"""End-to-end `vlaad train` -> `vlaad evaluate` on a synthetic manifest, and bad-manifest errors."""

from __future__ import annotations

import argparse
import json
import re
import shutil

import pytest
import torch

from vlaad_plugin.cli import main
from vlaad_plugin.training.backbone_training import BACKBONE_OBJECTIVES
from vlaad_plugin.training.cli import add_train_arguments
from vlaad_plugin.training.synthetic import write_synthetic_manifest

torch.set_num_threads(1)

TRAIN_ARGS = [
    "--preset",
    "tiny",
    "--backbone-steps",
    "4",
    "--backbone-batch",
    "4",
    "--epochs",
    "30",
    "--seeds",
    "2",
    "--quiet",
    "--threads",
    "1",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_ds")
    return write_synthetic_manifest(root, 10, 10, length=16, size=32, seed=0)


@pytest.fixture(scope="module")
def run_dir(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    rc = main(["train", "--manifest", str(dataset), "--out", str(out), *TRAIN_ARGS])
    assert rc == 0
    return out


def test_train_writes_a_loadable_run(run_dir):
    from vlaad_plugin import RiskToken
    from vlaad_plugin.scorer import VLAADScorer

    scorer = VLAADScorer.from_pretrained(run_dir)
    assert scorer.provenance["variant"] == "full" and scorer.provenance["mil"] is True
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert scorer.threshold == pytest.approx(metrics["threshold"])
    assert 0.0 < metrics["threshold"] < 1.0
    token = RiskToken.from_pretrained(run_dir, frame_stride=1)
    p = token.step(torch.zeros(32, 32, 3, dtype=torch.uint8).numpy())
    assert 0.0 <= float(p) <= 1.0
    run = json.loads((run_dir / "run.json").read_text())
    assert run["seeds"] == [0, 1] and run["backbone"]["trained"] is True
    assert run["train_config"]["epochs"] == 30 and "torch" in run["versions"]
    assert sorted(p.name for p in (run_dir / "heads").iterdir()) == sorted(
        f"{v}_seed{s}.safetensors"
        for v in ("full", "no_adapter", "no_mil", "no_text")
        for s in (0, 1)
    )
    assert (run_dir / "backbone" / "model.safetensors").is_file()
    no_mil = VLAADScorer.from_pretrained(run_dir / "no_mil")  # the clip-level counterpart
    assert no_mil.provenance["variant"] == "no_mil" and no_mil.provenance["mil"] is False
    torch.testing.assert_close(
        no_mil.video_encoder.state_dict(), scorer.video_encoder.state_dict(), rtol=0, atol=0
    )
    assert (run_dir / "plots" / "roc.png").stat().st_size > 1000
    assert any(p.name.startswith("risk_collision_") for p in (run_dir / "plots").iterdir())


def test_collision_class_is_learned(run_dir):
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["split"] == "test" and metrics["n_collision"] > 0
    assert metrics["auc"] >= 0.85, metrics["variants"]["full"]
    for name in ("no_text", "no_adapter", "no_mil", "full"):
        assert len(metrics["variants"][name]["per_seed"]) == 2
    table = (run_dir / "table.md").read_text()
    for row in ("X-CLIP zero-shot", "w/o Text", "w/o Adapter", "w/o MIL", "Full Model"):
        assert row in table
    assert "±" in table and "peak within ±1 s" in table


def test_evaluate_uses_cache_and_rewrites_metrics(run_dir, dataset, capsys):
    (run_dir / "metrics.json").unlink()
    rc = main(
        ["evaluate", "--run", str(run_dir), "--manifest", str(dataset), "--quiet", "--split", "all"]
    )
    assert rc == 0
    out = capsys.readouterr().out
    last = json.loads(out.strip().splitlines()[-1])
    assert set(last) >= {"auc", "f1", "accuracy", "threshold"}
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["split"] == "all" and metrics["n_clips"] == 20
    assert metrics["cache_hit"] is True  # same backbone, same manifest: no backbone run
    assert metrics["auc"] == pytest.approx(last["auc"])
    assert metrics["auc"] >= 0.85


def _copy(dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(dataset.parent, root, ignore=shutil.ignore_patterns(".vlaad-cache"))
    return root / "manifest.jsonl"


def _edit_line(path, n, **changes):
    lines = path.read_text().splitlines()
    row = json.loads(lines[n])
    for k, v in changes.items():
        if v is None:
            row.pop(k)
        else:
            row[k] = v
    lines[n] = json.dumps(row)
    path.write_text("\n".join(lines) + "\n")
    return row


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"caption": None}, r"manifest line 2: missing required field\(s\) \['caption'\]"),
        ({"label": "crash"}, r"manifest line 2: field 'label': expected one of"),
    ],
)
def test_bad_manifest_lines(dataset, tmp_path, capsys, change, message):
    path = _copy(dataset, tmp_path)
    _edit_line(path, 1, **change)
    rc = main(["train", "--manifest", str(path), "--out", str(tmp_path / "r"), *TRAIN_ARGS])
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)


def test_unreadable_video_then_skip_bad(dataset, tmp_path, capsys):
    path = _copy(dataset, tmp_path)
    row = json.loads(path.read_text().splitlines()[4])
    (path.parent / row["frames"]).write_bytes(b"\x00garbage")
    args = ["--manifest", str(path), "--out", str(tmp_path / "r"), *TRAIN_ARGS]
    args[args.index("--backbone-steps") + 1] = "3"
    args[args.index("--seeds") + 1] = "1"
    args[args.index("--epochs") + 1] = "3"
    assert main(["train", *args, "--variants", "full"]) == 2
    err = capsys.readouterr().err
    assert "manifest line 5" in err and row["frames"] in err and "--skip-bad" in err
    assert main(["train", *args, "--variants", "full", "--skip-bad", "--no-plots"]) == 0
    run = json.loads((tmp_path / "r" / "run.json").read_text())
    assert list(run["skipped_clips"]) == [row["clip_id"]]
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["skipped"] == 1


def test_missing_manifest_and_one_class(tmp_path, capsys):
    assert (
        main(
            [
                "train",
                "--manifest",
                str(tmp_path / "nope.jsonl"),
                "--out",
                str(tmp_path / "r"),
                *TRAIN_ARGS,
            ]
        )
        == 2
    )
    assert "manifest not found" in capsys.readouterr().err
    path = write_synthetic_manifest(tmp_path / "one", 0, 6, length=10, size=32)
    assert main(["train", "--manifest", str(path), "--out", str(tmp_path / "r"), *TRAIN_ARGS]) == 2
    assert "both collision and normal" in capsys.readouterr().err


@pytest.fixture(scope="module")
def xclip_dir(tmp_path_factory):
    """A tiny random X-CLIP checkpoint with a (toy) CLIP tokenizer, as `from_pretrained` reads."""
    import string

    from transformers import CLIPTokenizer, XCLIPConfig, XCLIPModel

    from vlaad_plugin.config import ScorerConfig

    d = tmp_path_factory.mktemp("xclip")
    vocab = {"!": 0, "<|startoftext|>": 98, "<|endoftext|>": 99}  # EOS has the largest id
    for i, ch in enumerate(string.ascii_lowercase):
        vocab[ch] = 1 + i
        vocab[ch + "</w>"] = 27 + i
    (d / "vocab.json").write_text(json.dumps(vocab))
    (d / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(
        vocab_file=str(d / "vocab.json"), merges_file=str(d / "merges.txt"), pad_token="!"
    )
    tok.save_pretrained(d)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        XCLIPModel(XCLIPConfig(**ScorerConfig.tiny().xclip)).save_pretrained(d)
    return d


def test_frozen_xclip_backbone_and_zero_shot_row(dataset, xclip_dir, tmp_path):
    from vlaad_plugin.backbone import VideoEncoder, load_xclip
    from vlaad_plugin.scorer import VLAADScorer

    out = tmp_path / "run"
    rc = main(
        [
            "train",
            "--manifest",
            str(dataset),
            "--out",
            str(out),
            "--backbone",
            str(xclip_dir),
            "--epochs",
            "5",
            "--seeds",
            "1",
            "--variants",
            "zero_shot,full",
            "--quiet",
            "--no-plots",
            "--threads",
            "1",
        ]
    )
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    zs = metrics["variants"]["zero_shot"]["per_seed"][0]
    assert 0.0 <= zs["auc"] <= 1.0 and -1.0 <= zs["threshold"] <= 1.0
    table = (out / "table.md").read_text()
    zero_row = next(line for line in table.splitlines() if "zero-shot" in line)
    assert "n/a" not in zero_row
    run = json.loads((out / "run.json").read_text())
    assert run["backbone"]["trained"] is False and run["text_encoder"].startswith("xclip-text:")
    # the checkpoint stayed frozen: the saved video encoder equals the original weights
    scorer = VLAADScorer.from_pretrained(out)
    original = VideoEncoder.from_xclip(load_xclip(xclip_dir)).state_dict()
    for k, v in scorer.video_encoder.state_dict().items():
        assert torch.equal(v, original[k]), k


def test_backbone_objective_choices_match_the_trainer():
    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    action = next(a for a in parser._actions if a.dest == "backbone_objective")
    assert tuple(action.choices) == BACKBONE_OBJECTIVES


def test_wide_frames_rule_reaches_the_saved_scorer(dataset, xclip_dir, tmp_path):
    from vlaad_plugin.scorer import VLAADScorer

    args = ["--epochs", "2", "--seeds", "1", "--variants", "full", "--quiet", "--no-plots"]
    out = tmp_path / "run"
    rc = main(
        ["train", "--manifest", str(dataset), "--out", str(out), "--backbone", str(xclip_dir)]
        + ["--wide-frames", "fold", *args]
    )
    assert rc == 0
    assert VLAADScorer.from_pretrained(out).config.wide_frames == "fold"
    # A trained scorer as the backbone keeps its rule; asking for another one is refused.
    again = ["train", "--manifest", str(dataset), "--out", str(tmp_path / "again")]
    assert main([*again, "--backbone", str(out), "--wide-frames", "letterbox", *args]) == 2
