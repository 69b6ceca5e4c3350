"""Rebuild a shipped scorer: collect (or reuse) its data, train it, package it with its card.

```
python -m vlaad_plugin.pretrained.build --out vlaad_plugin/pretrained/highway-embedded \\
    --work /tmp/hwe [--manifest /tmp/f/medium/manifest.jsonl]
```

1. Data: ``vlaad collect --preset medium --seed 0`` into ``WORK/data`` (resumable), unless
   ``--manifest`` names a collection made by that same command (checked on its
   ``collect_config.json``).
2. Training: ``vlaad train`` with `TRAIN_ARGS` (the recipe) into ``WORK/run``, its embedding
   cache in ``WORK/cache``.
3. Packaging (`package`): the run's main scorer (``config.json`` with ``provenance["shipped"]`` +
   ``model.safetensors``), the seed-0 heads of `SHIPPED_HEADS` (``heads/``: the demo's VLAAD and
   VLAAD-MIL rows are exported from them), ``table.md``, ``streaming.md``, ``metrics.json`` and
   ``CARD.md`` written from them (`write_card`).

This sits above training and collection (it drives both); nothing in the package imports it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from vlaad_plugin import pretrained
from vlaad_plugin._io import atomic_write_text
from vlaad_plugin._version import __version__
from vlaad_plugin.collect import collect
from vlaad_plugin.collect import preset as collect_preset
from vlaad_plugin.data.manifest import read_manifest
from vlaad_plugin.pipeline.stages import split_counts
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import cli as train_cli
from vlaad_plugin.training.streaming_eval import ORACLE_ROW

__all__ = [
    "COLLECT_PRESET",
    "COLLECT_SEED",
    "NAME",
    "SHIPPED_HEADS",
    "TRAIN_ARGS",
    "VERSION",
    "main",
    "package",
    "write_card",
]

NAME = pretrained.DEFAULT
VERSION = 1
"""Bumped whenever the shipped weights change."""
COLLECT_PRESET = "medium"
COLLECT_SEED = 0
DETERMINISM = (
    "Training is deterministic for a fixed seed on CPU: two runs of this command (and an "
    "earlier two-step `vlaad train` run of the same recipe) gave bitwise equal values in every "
    "backbone and head tensor and the same tables; only the order of the metadata in the "
    "safetensors headers differs."
)
MAIN_VARIANT = "no_adapter"
TRAIN_ARGS = (
    "--variants", "no_text,no_adapter,no_mil,full,anticipation,anticipation_mil",
    "--seeds", "3", "--seed", "0", "--main", MAIN_VARIANT, "--threads", "1", "--quiet",
)  # fmt: skip
"""The recipe: `vlaad train` flags besides --manifest/--out/--cache-dir (backbone: the embedded
default, trained 150 steps on caption alignment; heads: the paper's 50 epochs; 3 head seeds)."""
SHIPPED_HEADS = (MAIN_VARIANT, "full", "no_mil")
"""Seed-0 heads shipped beside the main scorer: the token default and the paper's two rows."""
SEED = 0
COPIED = ("table.md", "streaming.md", "metrics.json")


COMMAND = (
    f"python -m vlaad_plugin.pretrained.build --out vlaad_plugin/pretrained/{NAME} --work WORK"
)
"""The command that reproduces the shipped scorer (``--manifest M`` reuses a collection made by
``vlaad collect --preset medium --seed 0``; the result is the same)."""


def _check_collection(manifest: Path) -> None:
    """Refuse a manifest not made by ``vlaad collect --preset medium --seed 0``."""
    path = manifest.parent / "collect_config.json"
    if not path.is_file():
        raise ValueError(f"{manifest}: no collect_config.json beside it; not a `vlaad collect`")
    cfg = json.loads(path.read_text())
    if cfg.get("name") != COLLECT_PRESET or cfg.get("seed") != COLLECT_SEED:
        raise ValueError(
            f"{path}: collected with preset {cfg.get('name')!r} seed {cfg.get('seed')!r}; "
            f"{NAME} is trained on preset {COLLECT_PRESET!r} seed {COLLECT_SEED}"
        )


def _data(work: Path, manifest: Path | None, workers: int) -> Path:
    if manifest is not None:
        _check_collection(manifest)
        return manifest
    cfg = collect_preset(COLLECT_PRESET).replace(seed=COLLECT_SEED)
    collect(cfg, work / "data", resume=True, workers=workers, progress=False)
    return work / "data" / "manifest.jsonl"


def _train(manifest: Path, work: Path) -> Path:
    run_dir = work / "run"
    parser = argparse.ArgumentParser(prog="vlaad train")
    train_cli.add_train_arguments(parser)
    argv = ["--manifest", str(manifest), "--out", str(run_dir), "--cache-dir", str(work / "cache")]
    args = parser.parse_args([*argv, *TRAIN_ARGS])
    if train_cli.run_train(args) != 0:
        raise SystemExit(2)
    return run_dir


def package(run_dir: Path, out: Path, command: str) -> Path:
    """Write the shipped scorer directory ``out`` from the `vlaad train` run ``run_dir``."""
    run_dir, out = Path(run_dir), Path(out)
    scorer = VLAADScorer.from_pretrained(run_dir)
    if scorer.provenance.get("variant") != MAIN_VARIANT:
        raise ValueError(f"{run_dir}: main variant {scorer.provenance.get('variant')!r}, "
                         f"expected {MAIN_VARIANT!r}")  # fmt: skip
    scorer.provenance[pretrained.SHIPPED_KEY] = {
        "name": NAME,
        "version": VERSION,
        "vlaad_plugin_version": __version__,
        "command": command,
        "train_args": list(TRAIN_ARGS),
    }
    if out.exists():
        if any(out.iterdir()) and not (out / "CARD.md").is_file():
            raise ValueError(f"--out {out}: exists and is not a shipped scorer; not replacing it")
        shutil.rmtree(out)
    scorer.save_pretrained(out)
    (out / "heads").mkdir()
    for variant in SHIPPED_HEADS:
        name = f"{variant}_seed{SEED}.safetensors"
        shutil.copyfile(run_dir / "heads" / name, out / "heads" / name)
    for name in COPIED:
        shutil.copyfile(run_dir / name, out / name)
    write_card(out, run_dir, command)
    return out


def _split_table(manifest: Path) -> list[str]:
    """Clips, collision events (one per collision, however many re-cuts) and scenario
    configurations of each split, from the manifest itself."""
    records = read_manifest(manifest)
    lines = [
        "| split | clips | collision clips | collision events | normal clips | configurations |",
        "|---|---|---|---|---|---|",
    ]
    for split in ("train", "val", "test"):
        n = split_counts(records, split)
        configs = ", ".join(sorted({str(r.scenario) for r in records if r.split == split}))
        lines.append(
            f"| {split} | {n['clips']} | {n['collision_clips']} | {n['collision_events']} | "
            f"{n['clips'] - n['collision_clips']} | {configs} |"
        )
    return lines


def _dataset_tables(manifest: Path) -> str:
    """DATASET.md's collision / normal / collection sections (without the exact config)."""
    path = Path(manifest).parent / "DATASET.md"
    if not path.is_file():
        return "(DATASET.md missing beside the manifest)\n"
    text = path.read_text().split("## Exact collection config")[0]
    body = text.split("\n", 1)[1] if text.startswith("# ") else text
    return body.replace("\n## ", "\n### ").strip() + "\n"


def _per_scenario(stream: dict[str, Any], variant: str) -> list[str]:
    seed0 = stream["variants"][variant]["per_seed"][0]["per_scenario"]
    lines = [
        "| scenario | events | collision-free episodes | window AUC | window AP | "
        "false alarms / min |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in sorted(seed0.items()):
        lines.append(
            f"| {name} | {m['n_collision_events']} | {m['n_collision_free']} | "
            f"{_num(m['window_auc'])} | {_num(m['window_ap'])} | "
            f"{_num(m['false_alarms_per_min'], 1)} |"
        )
    return lines


def _num(value: Any, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _means(stream: dict[str, Any], variant: str) -> dict[str, float]:
    return {k: v["mean"] for k, v in stream["variants"][variant]["mean_std"].items()}


def _choice(stream: dict[str, Any]) -> list[str]:
    """Why the main variant is the token default: its streaming means beside the others'."""
    lines = [
        "| head | window AUC | window AP | false alarms / min |",
        "|---|---|---|---|",
    ]
    for variant in stream["variants"]:
        m = _means(stream, variant)
        mark = "**" if variant == MAIN_VARIANT else ""
        lines.append(
            f"| {mark}{variant}{mark} | {_num(m['window_auc'])} | {_num(m['window_ap'])} | "
            f"{_num(m['false_alarms_per_min'], 1)} |"
        )
    return lines


def _thresholds(metrics: dict[str, Any], stream: dict[str, Any]) -> str:
    """The shipped head's two thresholds: clip-level (config.json) and streaming (val windows)."""
    clip = metrics["variants"][MAIN_VARIANT]["per_seed"][SEED]["threshold"]
    window = stream["variants"][MAIN_VARIANT]["per_seed"][SEED]["threshold"]
    rule = stream["config"]["rule"]
    return (
        f"Thresholds of the shipped head: {clip:.3f} in config.json (`scorer.threshold`, Youden's "
        f"J over validation clips) and {window:.3f} for the streaming figures ({rule} over "
        "validation windows, the one to use for a per-frame warning)."
    )


def _seed_line(stream: dict[str, Any]) -> str:
    """The shipped head's own streaming figures (one seed, not the mean) and how firm the choice
    is against the runner-up."""
    one = stream["variants"][MAIN_VARIANT]["per_seed"][SEED]["overall"]
    means = {v: _means(stream, v)["window_auc"] for v in stream["variants"] if v != ORACLE_ROW}
    runner = max((v for v in means if v != MAIN_VARIANT), key=means.get)
    std = stream["variants"][MAIN_VARIANT]["mean_std"]["window_auc"]["std"]
    return (
        f"The shipped head is seed {SEED}: window AUC {_num(one['window_auc'])}, AP "
        f"{_num(one['window_ap'])}, false alarms {_num(one['false_alarms_per_min'], 2)} / min, "
        f"episode AUC {_num(one['episode_auc'])}. The margin over the runner-up ({runner}, window "
        f"AUC {_num(means[runner])}) is about {abs(means[MAIN_VARIANT] - means[runner]) / std:.1f} "
        "seed standard deviations: a weak preference, decided mostly by AP and false alarms."
    )


def _limits(stream: dict[str, Any], variant: str, confound: dict[str, Any]) -> list[str]:
    m = _means(stream, variant)
    events = stream["report_collision_events"]
    agent = ", ".join(f"{k} {v['agent_auc']:.2f}" for k, v in confound.items())
    return [
        f"- Issue 14's targets are **not met**: window AUC {_num(m['window_auc'])} (target >= "
        f"0.90), AP {_num(m['window_ap'])} (>= 0.85), false alarms "
        f"{_num(m['false_alarms_per_min'], 1)} / min (<= 0.2), peak within ±1 s "
        f"{_num(m['peak_within_tol'], 2)} (>= 0.80). It is a working default, not a converged one.",
        f"- Episode AUC (each episode ranked by its highest risk before the impact) is "
        f"{_num(m['episode_auc'])}, below chance: by its peak before the impact, the token does not "
        "yet tell an episode that ends in a collision from a safe one.",
        f"- The test split holds {events} collision events: every figure above rests on them, "
        "and thresholds chosen on the (also small) validation split are unstable.",
        f"- mTTA {_num(m['mtta_s'], 2)} s would pass the >= 2.0 s target, but at a low threshold "
        "that fires often (false alarms above): read it with AP.",
        "- Driving style predicts the label (collision clips come mostly from the failing agent, "
        f"normal clips mostly from the expert): the agent alone gives a clip AUC of {agent}.",
        "- Frames: only the project's own 128 px top-down render (`vlaad_plugin.sim`). Stock "
        "highway-env renders, dash cams or other cameras are **not supported**; the token's "
        "foreign-frame check (`frame_stats` in config.json) warns on them (README 'Cameras').",
    ]


def write_card(out: Path, run_dir: Path, command: str) -> Path:
    """``out/CARD.md``: data, training command, streaming metrics, limits (from the run)."""
    metrics = json.loads((Path(run_dir) / "metrics.json").read_text())
    run = json.loads((Path(run_dir) / "run.json").read_text())
    stream = metrics["streaming"]
    manifest = Path(run["manifest"])
    lines = [
        f"# {NAME} (version {VERSION})",
        "",
        f"The VLAAD scorer that ships with vlaad-plugin {__version__}: the offline embedded "
        "X-CLIP backbone (128 px, 8 frames, trained from scratch on caption alignment, then "
        f"frozen) with the `{MAIN_VARIANT}` head (VLAAD-MIL w/o adapter: a linear detector on the "
        "frozen video embedding, trained with BCE on LSE-pooled snippet bags), the variant "
        "with the best streaming window AUC and AP on the test split (table below). `heads/` also holds the paper's VLAAD (`no_mil`) and VLAAD-MIL "
        "(`full`) heads on the same backbone.",
        "",
        "```python",
        "from vlaad_plugin import RiskToken, VLAADScorer",
        "",
        f'scorer = VLAADScorer.from_pretrained("{NAME}")',
        f'token = RiskToken.from_pretrained("{NAME}", frame_stride=5)',
        "```",
        "",
        "## Data",
        "",
        f"highway-Collide, `vlaad collect --preset {COLLECT_PRESET} --seed {COLLECT_SEED} "
        "--workers 2`; splits by scenario configuration and seed, never by clip. Frames: the "
        "project's own 128 px top-down sim render (`vlaad_plugin.sim`) at 4 Hz.",
        "",
        *_split_table(manifest),
        "",
        _dataset_tables(manifest),
        "## Training",
        "",
        f"`{command}`, which runs `vlaad train --manifest M --out RUN --cache-dir CACHE "
        f"{' '.join(TRAIN_ARGS)}` ({run['timings_s']['total']:.0f} s on the build machine; "
        f"backbone {run['backbone'].get('steps')} steps). `--manifest M` reuses a collection "
        f"made by the same `vlaad collect` command instead of collecting. {DETERMINISM}",
        "",
        _thresholds(metrics, stream),
        "",
        "## Why this head is the token default",
        "",
        "The token is read causally, frame by frame, so the streaming metrics on the test split "
        "decide (mean of 3 head seeds; the clip-level AUC below ranks VLAAD w/o MIL first, but "
        "clips are not what the policy sees):",
        "",
        *_choice(stream),
        "",
        _seed_line(stream),
        "",
        "## Streaming metrics (the token as a policy reads it)",
        "",
        (Path(run_dir) / "streaming.md").read_text().split("\n\nPer scenario")[0].strip(),
        "",
        f"Per scenario, shipped head `{MAIN_VARIANT}` (seed 0):",
        "",
        *_per_scenario(stream, MAIN_VARIANT),
        "",
        "## Clip-level table (test split)",
        "",
        (Path(run_dir) / "table.md").read_text().strip(),
        "",
        "## Known limits",
        "",
        *_limits(stream, MAIN_VARIANT, metrics.get("agent_confound") or {}),
        "",
    ]
    path = Path(out) / "CARD.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m vlaad_plugin.pretrained.build")
    parser.add_argument("--out", required=True, type=Path, help="the shipped scorer directory")
    parser.add_argument("--work", required=True, type=Path, help="data, run and cache folder")
    parser.add_argument("--manifest", type=Path, default=None,
                        help=f"reuse a `vlaad collect --preset {COLLECT_PRESET}` collection")  # fmt: skip
    parser.add_argument("--run", type=Path, default=None,
                        help="package this finished `vlaad train` run (made with TRAIN_ARGS) "
                        "instead of training")  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="collection workers")
    args = parser.parse_args(argv)
    try:
        manifest = _data(args.work, args.manifest, args.workers) if args.run is None else None
        run_dir = args.run or _train(manifest, args.work)
        out = package(run_dir, args.out, COMMAND)
    except (ValueError, FileNotFoundError) as err:
        print(f"build: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
