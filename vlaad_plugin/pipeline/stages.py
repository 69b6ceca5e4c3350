"""The pipeline's generic stages: collect, scorers, evaluate (the policy stages are the recipe's)."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlaad_plugin import pretrained
from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.rollout import RolloutConfig, evaluate
from vlaad_plugin.closedloop.routes import Route
from vlaad_plugin.collect import collect
from vlaad_plugin.collect import preset as collect_preset
from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.data.manifest import read_manifest
from vlaad_plugin.data.video import load_clip
from vlaad_plugin.pipeline.presets import PipelinePreset
from vlaad_plugin.recipes.base import POLICY_STAGES
from vlaad_plugin.training import BackboneTrainConfig, export_variant, train_scorer
from vlaad_plugin.training.streaming_eval import StreamingConfig

__all__ = [
    "SCORER_SOURCES",
    "STAGES",
    "ClipData",
    "Evaluation",
    "collect_stage",
    "evaluate_stage",
    "read_records",
    "scorer_config",
    "scorer_dirs",
    "scorers_stage",
    "scorer_sources",
    "scorers_source",
    "shipped_scorers_stage",
    "split_counts",
]

# "diagnosis": the optional oracle / placebo / shield rows (`vlaad_plugin.pipeline.diagnosis`).
STAGES = ("collect", "scorers", *POLICY_STAGES, "evaluate", "diagnosis", "report")


SCORER_SOURCES = ("train", "shipped")
"""Where the demo's scorers come from: trained on the run's data (the default), or the shipped
`pretrained.DEFAULT` scorer's VLAAD-MIL and VLAAD heads (`shipped_scorers_stage`). A shipped
scorer's name (`pretrained.names()`) picks that one instead, and a `vlaad train` run directory
that one's heads (`scorers_source`): e.g. a scorer trained on the crashes of the policy it guards
(`vlaad collect --failing-agent-checkpoint`)."""


def scorer_sources() -> tuple[str, ...]:
    """Every name ``--scorers`` takes: `SCORER_SOURCES`, then the shipped scorers' names (or a
    `vlaad train` run directory)."""
    return (*SCORER_SOURCES, *pretrained.names())


def scorers_source(scorers: str) -> str | None:
    """The scorer a ``--scorers`` value stands for: a shipped scorer's name (``"shipped"``:
    `pretrained.DEFAULT`), a `vlaad train` run directory (resolved, as a string), or None for
    ``"train"``. A directory wins over a shipped name, as in `pretrained.resolve`.

    Raises:
        ValueError: neither one of `scorer_sources()` nor a directory holding the seed-0 heads
            of `SHIPPED_ROWS` (``heads/full_seed0.safetensors``, ``heads/no_mil_seed0...``).
    """
    path = Path(scorers)
    if scorers and path.is_dir():
        missing = [
            v
            for v in SHIPPED_ROWS.values()
            if not (path / "heads" / f"{v}_seed0.safetensors").is_file()
        ]
        if missing:
            raise ValueError(
                f"--scorers {scorers}: a scorer directory must be a `vlaad train` run with the "
                f"seed-0 heads {list(SHIPPED_ROWS.values())} (vlaad train --variants "
                f"full,no_mil,... --seed 0); missing {missing}"
            )
        return str(path.resolve())
    if scorers not in scorer_sources():
        raise ValueError(
            f"scorers: expected one of {list(scorer_sources())} or a `vlaad train` run "
            f"directory, got {scorers!r}"
        )
    if scorers == "train":
        return None
    return pretrained.DEFAULT if scorers == "shipped" else scorers


SHIPPED_ROWS = {"vlaad_mil": "full", "vlaad": "no_mil"}
"""The head of the shipped scorer each demo scorer is exported from (the paper's two rows)."""


def scorer_config(preset: PipelinePreset) -> ScorerConfig:
    """The scorer of a preset: the offline default backbone, or a tiny one for tests."""
    if preset.scorer == "tiny":
        return ScorerConfig.tiny(text_encoder="minilm")
    return ScorerConfig.embedded()


def scorer_dirs(root: Path) -> dict[str, Path]:
    """Where the two scorers of a run live."""
    return {"vlaad_mil": root / "scorers" / "vlaad_mil", "vlaad": root / "scorers" / "vlaad"}


def collect_stage(
    preset: PipelinePreset,
    root: Path,
    *,
    manifest: str | os.PathLike | None,
    seed: int,
    workers: int,
    executor: Any,
    progress: bool,
) -> dict[str, Any]:
    """The clip dataset: ``manifest`` as given, or collected into ``root / "data"``."""
    if manifest is not None:
        path = Path(manifest).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"--manifest {path}: no such file")
        return {"manifest": str(path), "collected": False}
    cfg = collect_preset(preset.collect).replace(seed=seed, **dict(preset.collect_overrides))
    summary = collect(
        cfg, root / "data", resume=True, workers=workers, executor=executor, progress=progress
    )
    return {
        "manifest": str((root / "data" / "manifest.jsonl").resolve()),
        "collected": True,
        "clips": summary.clips_total,
        "collect_config": cfg.to_dict(),
    }


def _configs(records, split: str) -> list[str]:
    return sorted({str(r.scenario) for r in records if r.split == split and r.scenario})


@dataclass(frozen=True)
class ClipData:
    """What the later stages need of the clip dataset.

    Attributes:
        manifest: the manifest path.
        train_configs: the train split's scenario configurations.
        held_out: the val (else test) split's configurations: the evaluation routes.
        frame_size: the clips' frame side in pixels.
    """

    manifest: Path
    train_configs: list[str]
    held_out: list[str]
    frame_size: int

    @classmethod
    def from_collect(cls, info: Mapping[str, Any]) -> ClipData:
        """Read the manifest the collect stage names."""
        manifest = Path(info["manifest"])
        records = read_manifest(manifest)
        train_configs = _configs(records, "train")
        held_out = _configs(records, "val") or _configs(records, "test")
        if not train_configs or not held_out:
            raise ValueError(
                f"{manifest}: expected clips with scenario configurations in both the train and "
                f"the val split (scenario-based splits), got train {train_configs}, val {held_out}"
            )
        frame_size = int(info.get("collect_config", {}).get("frame_size", 0))
        if not frame_size:
            frame_size = int(load_clip(records[0], manifest.parent).shape[1])
        return cls(manifest, train_configs, held_out, frame_size)


def scorers_stage(
    preset: PipelinePreset,
    root: Path,
    manifest: Path,
    *,
    seed: int,
    progress: bool,
) -> dict[str, Any]:
    """The backbone trained on the train split, then frozen, with a VLAAD-MIL head and a
    clip-level VLAAD head; returns their open-loop metrics."""
    dirs = scorer_dirs(root)
    common = dict(
        epochs=preset.head_epochs,
        seed=seed,
        n_seeds=1,
        plots=preset.name != "smoke",
        progress=progress,
        cache_dir=root / "cache",
        streaming=StreamingConfig(),
    )
    train_scorer(
        manifest,
        dirs["vlaad_mil"],
        mil=True,
        variants=("full",),
        scorer_config=scorer_config(preset),
        backbone_config=BackboneTrainConfig(steps=preset.backbone_steps),
        **common,
    )
    train_scorer(
        manifest,
        dirs["vlaad"],
        mil=False,
        variants=("no_mil",),
        backbone=dirs["vlaad_mil"] / "backbone",
        **common,
    )
    out = {}
    records = read_manifest(manifest)
    for name, d in dirs.items():
        path = d / "metrics.json"
        m = json.loads(path.read_text()) if path.is_file() else {}
        out[name] = {k: m.get(k) for k in ("auc", "f1", "accuracy", "threshold", "split")}
        if m.get("split"):  # beside every AUC: how many collision events it rests on
            out[name]["split_counts"] = split_counts(records, str(m["split"]))
        out[name]["streaming"] = _streaming_summary(m.get("streaming"), m.get("variant"))
    return {"open_loop": out}


def shipped_scorers_stage(root: Path, name: str = pretrained.DEFAULT) -> dict[str, Any]:
    """The demo's two scorers from a shipped scorer (or a `vlaad train` run directory) instead
    of training: its seed-0 VLAAD-MIL (``full``) and VLAAD (``no_mil``) heads on its frozen
    backbone, each written as a scorer directory; their open-loop metrics are that scorer's own
    (its test, else val, split)."""
    source = pretrained.resolve(name)
    shipped = pretrained.shipped_name(name)
    label = f"shipped {name}" if shipped is not None else str(source)
    metrics = json.loads((source / "metrics.json").read_text())
    out: dict[str, Any] = {}
    for row, variant in SHIPPED_ROWS.items():
        export_variant(source, variant, scorer_dirs(root)[row], seed=0)
        seed0 = metrics["variants"][variant]["per_seed"][0]
        out[row] = {k: seed0.get(k) for k in ("auc", "f1", "accuracy", "threshold")}
        out[row]["split"] = f"{label} {metrics.get('split')}"  # not this run's data
        out[row]["split_counts"] = {
            "clips": metrics.get("n_clips"),
            "collision_clips": metrics.get("n_collision"),
            "collision_events": metrics.get("n_collision_events"),
        }
        stream = metrics.get("streaming") or {}
        out[row]["streaming"] = _streaming_summary(stream, variant, seed=0)
    info: dict[str, Any] = {"open_loop": out}
    if shipped is not None:
        info.update(source="shipped", shipped=pretrained.shipped_info(name))
    else:
        provenance = json.loads((source / "config.json").read_text()).get("provenance") or {}
        info.update(source="directory", directory=str(source.resolve()), provenance=provenance)
    what = f"the shipped {name!r} heads" if shipped is not None else f"the heads of {source}"
    info["note"] = (
        f"scorers not trained on this run's data: {what} {SHIPPED_ROWS}; open-loop metrics are "
        f"from its own {metrics.get('split')} split" + (" (CARD.md)" if shipped is not None else "")
    )
    return info


def _streaming_summary(
    stream: Mapping[str, Any] | None, variant: str | None, seed: int | None = None
) -> dict | None:
    """The main head's streaming means (the token as the policies read it: causal, every frame,
    whole held-out episodes; `vlaad_plugin.training.streaming`) and what they rest on; with
    ``seed``, that seed's figures instead of the means."""
    if not stream or variant not in stream.get("variants", {}):
        return None
    entry = stream["variants"][variant]
    if seed is None:
        values = {k: v["mean"] for k, v in entry["mean_std"].items()}
    else:
        one = next(s for s in entry["per_seed"] if s["seed"] == seed)
        values = {**one["overall"], "threshold": one["threshold"]}
    keys = ("window_auc", "window_ap", "episode_auc", "mtta_s", "tta_at_recall_s",
            "false_alarms_per_min", "threshold")  # fmt: skip
    return {
        **{k: values[k] for k in keys},
        "split": stream["report_split"],
        "episodes": stream["report_episodes"],
        "collision_events": stream["report_collision_events"],
        "horizon_s": stream["horizon_s"],
        "note": stream["note"],
    }


def split_counts(records: Sequence[Any], split: str) -> dict[str, int]:
    """Clips, collision clips and collision *events* of one split of a manifest: an event is one
    collision, however many clips (re-cuts, ``parent_id``) were cut from it."""
    clips = [r for r in records if r.split == split]
    collisions = [r for r in clips if r.label == "collision"]
    return {
        "clips": len(clips),
        "collision_clips": len(collisions),
        "collision_events": len({r.parent_id or r.clip_id for r in collisions}),
    }


@dataclass(frozen=True)
class Evaluation:
    """What the evaluate stage ran: routes x seeds of each row's agent factory."""

    routes: Sequence[Route]
    seeds: Sequence[int]
    rollout: RolloutConfig
    factories: Mapping[str, Any]


def evaluate_stage(ev: Evaluation, path: Path, *, executor: Any, progress: bool) -> dict[str, Any]:
    """Every row on routes x seeds, closed loop; the records go to ``path``."""
    rows = evaluate(
        ev.factories, ev.routes, ev.seeds, ev.rollout, executor=executor, progress=progress
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, rows)
    return {"episodes": sum(len(v) for v in rows.values())}


def read_records(path: Path) -> dict[str, list[dict[str, Any]]]:
    """The per-episode records the evaluate stage wrote."""
    return json.loads(path.read_text())
