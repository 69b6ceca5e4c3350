"""Rebuild a shipped scorer: collect (or reuse) its data, train it, package it with its card.

```
python -m vlaad_plugin.pretrained.build [--name highway-embedded] \\
    --out vlaad_plugin/pretrained/highway-embedded --work /tmp/hwe [--manifest M] [--run R]
```

Each shipped scorer has a `Recipe` (`vlaad_plugin.pretrained.recipes.RECIPES`, by name):

1. Data: ``vlaad collect`` (or ``vlaad collect-stock``: `Recipe.collector`) with the recipe's
   `Recipe.collect_args` into ``WORK/data`` (resumable), unless ``--manifest`` names a collection
   made by that same command (its ``collect_config.json`` is checked field by field).
2. Training: ``vlaad train`` with `Recipe.train_args` into ``WORK/run``, its embedding cache in
   ``WORK/cache``; or ``--run`` names a finished run, checked to have been trained with those
   flags on such a collection.
3. Packaging (`package`): the run's main scorer (``config.json`` with ``provenance["shipped"]`` +
   ``model.safetensors``), the seed-0 heads of `Recipe.shipped_heads` (``heads/``: the demo's VLAAD
   and VLAAD-MIL rows are exported from them), ``table.md``, ``streaming.md``, ``metrics.json``
   and ``CARD.md`` written from them (`write_card`).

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
from vlaad_plugin.collect import collect, collect_stock
from vlaad_plugin.data.manifest import read_manifest
from vlaad_plugin.pipeline.stages import split_counts
from vlaad_plugin.pretrained.recipes import HIGHWAY_EMBEDDED, RECIPES, Recipe
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training import cli as train_cli
from vlaad_plugin.training.streaming_eval import ORACLE_ROW

__all__ = ["check_run", "main", "package", "write_card"]

SEED = 0
"""The head seed that ships (of the recipe's 3)."""
COPIED = ("table.md", "streaming.md", "metrics.json")
_DATA = {"collect": "highway-Collide", "collect-stock": "highway-env's own registered envs"}
_SPLITS_BY = {"collect": "scenario configuration and seed", "collect-stock": "seed"}
_RUN_FLAGS = ("manifest", "out", "cache_dir", "quiet")
"""`vlaad train` flags that say where, not how: ignored when a ``--run`` is checked."""


def _check_collection(manifest: Path, recipe: Recipe) -> None:
    """Refuse a manifest not made by the recipe's `vlaad collect` command."""
    path = Path(manifest).parent / "collect_config.json"
    if not path.is_file():
        raise ValueError(f"{manifest}: no collect_config.json beside it; not a "
                         f"`vlaad {recipe.collector}` collection")  # fmt: skip
    recorded = json.loads(path.read_text())
    changed = recipe.collect_config().differing_fields(recorded)
    if changed:
        made = (f"preset {recorded.get('name')!r} seed {recorded.get('seed')!r}"
                if "name" in recorded else "another config")  # fmt: skip
        raise ValueError(
            f"{path}: collected with {made} (fields {changed} differ); {recipe.name} is trained "
            f"on `vlaad {recipe.collector} {' '.join(recipe.collect_args)}`"
        )


def _data(recipe: Recipe, work: Path, manifest: Path | None, workers: int) -> Path:
    if manifest is not None:
        _check_collection(manifest, recipe)
        return manifest
    run = collect_stock if recipe.collector == "collect-stock" else collect
    run(recipe.collect_config(), work / "data", resume=True, workers=workers, progress=False)
    return work / "data" / "manifest.jsonl"


def _train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vlaad train")
    train_cli.add_train_arguments(parser)
    return parser


def _train(recipe: Recipe, manifest: Path, work: Path) -> Path:
    run_dir = work / "run"
    argv = ["--manifest", str(manifest), "--out", str(run_dir), "--cache-dir", str(work / "cache")]
    if train_cli.run_train(_train_parser().parse_args([*argv, *recipe.train_args])) != 0:
        raise SystemExit(2)
    return run_dir


def check_run(run_dir: Path, recipe: Recipe) -> None:
    """Refuse a finished run not trained with the recipe's flags on the recipe's collection."""
    path = Path(run_dir) / "run.json"
    if not path.is_file():
        raise ValueError(f"--run {run_dir}: no run.json; not a `vlaad train` run directory")
    run = json.loads(path.read_text())
    if "train" not in run["argv"]:
        raise ValueError(f"--run {run_dir}: run.json's argv {run['argv']} is not a `vlaad train` "
                         "command line; cannot tell how it was trained")  # fmt: skip
    argv = run["argv"][run["argv"].index("train") + 1 :]
    parser = _train_parser()
    made, unknown = parser.parse_known_args(argv)
    wanted = parser.parse_args(["--manifest", run["manifest"], "--out", "-", *recipe.train_args])
    changed = [k for k, v in vars(made).items() if k not in _RUN_FLAGS and v != vars(wanted)[k]]
    changed = sorted(changed) + unknown
    if changed:
        raise ValueError(
            f"--run {run_dir}: trained with other `vlaad train` flags ({changed} differ from "
            f"{recipe.name}'s {' '.join(recipe.train_args)})"
        )
    _check_collection(Path(run["manifest"]), recipe)


def package(run_dir: Path, out: Path, recipe: Recipe = HIGHWAY_EMBEDDED) -> Path:
    """Write the shipped scorer directory ``out`` from the `vlaad train` run ``run_dir``."""
    run_dir, out = Path(run_dir), Path(out)
    scorer = VLAADScorer.from_pretrained(run_dir)
    if scorer.provenance.get("variant") != recipe.main_variant:
        raise ValueError(f"{run_dir}: main variant {scorer.provenance.get('variant')!r}, "
                         f"expected {recipe.main_variant!r}")  # fmt: skip
    scorer.provenance[pretrained.SHIPPED_KEY] = {
        "name": recipe.name,
        "version": recipe.version,
        "vlaad_plugin_version": __version__,
        "command": recipe.command,
        "train_args": list(recipe.train_args),
    }
    if out.exists():
        if any(out.iterdir()) and not (out / "CARD.md").is_file():
            raise ValueError(f"--out {out}: exists and is not a shipped scorer; not replacing it")
        shutil.rmtree(out)
    scorer.save_pretrained(out)
    (out / "heads").mkdir()
    for variant in recipe.shipped_heads:
        name = f"{variant}_seed{SEED}.safetensors"
        shutil.copyfile(run_dir / "heads" / name, out / "heads" / name)
    for name in COPIED:
        shutil.copyfile(run_dir / name, out / name)
    write_card(out, run_dir, recipe)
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


def _choice(stream: dict[str, Any], main: str) -> list[str]:
    """The main variant's streaming means beside the other heads'."""
    lines = [
        "| head | window AUC | window AP | false alarms / min |",
        "|---|---|---|---|",
    ]
    for variant in stream["variants"]:
        m = _means(stream, variant)
        mark = "**" if variant == main else ""
        name = "*oracle risk (privileged reference)*" if variant == ORACLE_ROW else variant
        lines.append(
            f"| {mark}{name}{mark} | {_num(m['window_auc'])} | {_num(m['window_ap'])} | "
            f"{_num(m['false_alarms_per_min'], 1)} |"
        )
    return lines


def _thresholds(metrics: dict[str, Any], stream: dict[str, Any], main: str) -> str:
    """The shipped head's two thresholds: clip-level (config.json) and streaming (val windows)."""
    clip = metrics["variants"][main]["per_seed"][SEED]["threshold"]
    window = stream["variants"][main]["per_seed"][SEED]["threshold"]
    rule = stream["config"]["rule"]
    return (
        f"Thresholds of the shipped head: {clip:.3f} in config.json (`scorer.threshold`, Youden's "
        f"J over validation clips) and {window:.3f} for the streaming figures ({rule} over "
        "validation windows, the one to use for a per-frame warning)."
    )


def _seed_line(stream: dict[str, Any], main: str) -> str:
    """The shipped head's own streaming figures (one seed, not the mean) and where it stands
    against the best other head."""
    one = stream["variants"][main]["per_seed"][SEED]["overall"]
    means = {v: _means(stream, v)["window_auc"] for v in stream["variants"] if v != ORACLE_ROW}
    runner = max((v for v in means if v != main), key=means.get)
    std = stream["variants"][main]["mean_std"]["window_auc"]["std"]
    gap = abs(means[main] - means[runner]) / std if std else float("inf")
    mine, theirs = _means(stream, main), _means(stream, runner)
    standing = (
        f"The margin over the runner-up ({runner}, window AUC {_num(means[runner])}) is about "
        f"{gap:.1f} seed standard deviations: a weak preference (AP {_num(mine['window_ap'])} "
        f"against {_num(theirs['window_ap'])}, false alarms "
        f"{_num(mine['false_alarms_per_min'], 1)} against "
        f"{_num(theirs['false_alarms_per_min'], 1)} per minute)."
        if means[main] >= means[runner]
        else f"{runner} ranks higher by window AUC ({_num(means[runner])} against "
        f"{_num(means[main])}, {gap:.1f} seed standard deviations)."
    )
    return (
        f"The shipped head is seed {SEED}: window AUC {_num(one['window_auc'])}, AP "
        f"{_num(one['window_ap'])}, false alarms {_num(one['false_alarms_per_min'], 2)} / min, "
        f"episode AUC {_num(one['episode_auc'])}. {standing}"
    )


def _backbone(backbone: dict[str, Any]) -> str:
    """How the run's backbone came to be, for the card's training paragraph."""
    if backbone.get("trained", True) is False:
        return "the backbone loaded frozen, not trained"
    return f"backbone {backbone.get('steps')} steps"


def _per_camera(stream: dict[str, Any], main: str) -> list[str]:
    """The shipped head's streaming figures per camera (seed 0); empty for one camera."""
    cameras = stream["variants"][main]["per_seed"][SEED].get("per_camera") or {}
    if not cameras:
        return []
    lines = [
        f"Per camera, shipped head `{main}` (seed {SEED}):",
        "",
        "| camera | events | collision-free episodes | window AUC | window AP | "
        "false alarms / min |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in cameras.items():
        lines.append(
            f"| {name} | {m['n_collision_events']} | {m['n_collision_free']} | "
            f"{_num(m['window_auc'])} | {_num(m['window_ap'])} | "
            f"{_num(m['false_alarms_per_min'], 1)} |"
        )
    return [*lines, ""]


def _limits(stream: dict[str, Any], recipe: Recipe, confound: dict[str, Any]) -> list[str]:
    m = _means(stream, recipe.main_variant)
    events = stream["report_collision_events"]
    agent = ", ".join(f"{k} {v['agent_auc']:.2f}" for k, v in confound.items())
    drivers = sorted({a for v in confound.values() for a in v.get("counts", {})})
    confounded = (
        f"- One driver (`{drivers[0]}`) drives every clip, so the driving agent does not "
        f"predict the label (agent-only clip AUC {agent})."
        if len(drivers) == 1
        else "- Driving style predicts the label (collision clips come mostly from the failing "
        "agent, normal clips mostly from the expert): the agent alone gives a clip AUC of "
        f"{agent}."
    )
    episode = (
        "below chance: by its peak before the impact, the token does not yet tell an episode "
        "that ends in a collision from a safe one"
        if m["episode_auc"] < 0.5
        else "little above chance: by its peak before the impact, the token barely tells an "
        "episode that ends in a collision from a safe one"
        if m["episode_auc"] < 0.6
        else "above chance"
    )
    mtta = (
        f"- mTTA {_num(m['mtta_s'], 2)} s would pass the >= 2.0 s target, but at a low threshold "
        "that fires often (false alarms above): read it with AP."
        if m["mtta_s"] is not None and m["mtta_s"] >= 2.0
        else f"- mTTA {_num(m['mtta_s'], 2)} s misses the >= 2.0 s target."
    )
    return [
        f"- Issue 14's targets are **not met**: window AUC {_num(m['window_auc'])} (target >= "
        f"0.90), AP {_num(m['window_ap'])} (>= 0.85), false alarms "
        f"{_num(m['false_alarms_per_min'], 1)} / min (<= 0.2), peak within ±1 s "
        f"{_num(m['peak_within_tol'], 2)} (>= 0.80). It is a working default, not a converged one.",
        f"- Episode AUC (each episode ranked by its highest risk before the impact) is "
        f"{_num(m['episode_auc'])}, {episode}.",
        f"- The test split holds {events} collision events: every figure above rests on them, "
        "and thresholds chosen on the (also small) validation split are unstable.",
        mtta,
        confounded,
        f"- {recipe.frames_limit}",
    ]


def write_card(out: Path, run_dir: Path, recipe: Recipe = HIGHWAY_EMBEDDED) -> Path:
    """``out/CARD.md``: data, training command, streaming metrics, limits (from the run)."""
    metrics = json.loads((Path(run_dir) / "metrics.json").read_text())
    run = json.loads((Path(run_dir) / "run.json").read_text())
    stream = metrics["streaming"]
    manifest = Path(run["manifest"])
    main = recipe.main_variant
    lines = [
        f"# {recipe.name} (version {recipe.version})",
        "",
        f"The VLAAD scorer that ships with vlaad-plugin {__version__}: {recipe.about}",
        "",
        "```python",
        "from vlaad_plugin import RiskToken, VLAADScorer",
        "",
        f'scorer = VLAADScorer.from_pretrained("{recipe.name}")',
        f'token = RiskToken.from_pretrained("{recipe.name}", frame_stride=5)',
        "```",
        "",
        "## Data",
        "",
        f"{_DATA[recipe.collector]}, `{recipe.collect_command}`; splits by "
        f"{_SPLITS_BY[recipe.collector]}, never by clip. {recipe.frames}",
        "",
        *_split_table(manifest),
        "",
        _dataset_tables(manifest),
        "## Training",
        "",
        f"`{recipe.command}`, which runs `vlaad train --manifest M --out RUN --cache-dir CACHE "
        f"{' '.join(recipe.train_args)}` ({run['timings_s']['total']:.0f} s on the build machine; "
        f"{_backbone(run['backbone'])}). `--manifest M` reuses a collection made by the same "
        f"`vlaad {recipe.collector}` command instead of collecting. "
        f"{recipe.determinism}",
        "",
        _thresholds(metrics, stream, main),
        "",
        "## Why this head is the token default",
        "",
        recipe.why,
        "",
        *_choice(stream, main),
        "",
        _seed_line(stream, main),
        "",
        "## Streaming metrics (the token as a policy reads it)",
        "",
        (Path(run_dir) / "streaming.md").read_text().split("\n\nPer ")[0].strip(),
        "",
        *_per_camera(stream, main),
        f"Per scenario, shipped head `{main}` (seed {SEED}):",
        "",
        *_per_scenario(stream, main),
        "",
        "## Clip-level table (test split)",
        "",
        (Path(run_dir) / "table.md").read_text().strip(),
        "",
        "## Known limits",
        "",
        *_limits(stream, recipe, metrics.get("agent_confound") or {}),
        "",
    ]
    path = Path(out) / "CARD.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m vlaad_plugin.pretrained.build")
    parser.add_argument("--name", choices=sorted(RECIPES), default=pretrained.DEFAULT,
                        help=f"the shipped scorer to build (default: {pretrained.DEFAULT})")  # fmt: skip
    parser.add_argument("--out", required=True, type=Path, help="the shipped scorer directory")
    parser.add_argument("--work", required=True, type=Path, help="data, run and cache folder")
    parser.add_argument("--manifest", type=Path, default=None,
                        help="reuse a collection made by the recipe's `vlaad collect` command")  # fmt: skip
    parser.add_argument("--run", type=Path, default=None,
                        help="package this finished `vlaad train` run (checked: the recipe's "
                        "flags on the recipe's collection) instead of training")  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="collection workers")
    args = parser.parse_args(argv)
    recipe = RECIPES[args.name]
    try:
        if args.run is None:
            run_dir = _train(
                recipe, _data(recipe, args.work, args.manifest, args.workers), args.work
            )
        else:
            check_run(args.run, recipe)
            run_dir = args.run
        out = package(run_dir, args.out, recipe)
    except (ValueError, FileNotFoundError) as err:
        print(f"build: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
