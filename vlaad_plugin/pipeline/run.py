"""`run_pipeline`: the stages of `vlaad demo` over one recipe, cached in a run directory."""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from vlaad_plugin import recipes
from vlaad_plugin.closedloop.routes import make_routes
from vlaad_plugin.executors import LocalExecutor
from vlaad_plugin.pipeline import stages as S
from vlaad_plugin.pipeline.diagnosis import DiagnosisConfig, run_diagnosis
from vlaad_plugin.pipeline.presets import PipelinePreset
from vlaad_plugin.pipeline.report import finalise_timings, write_report
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.recipes.base import POLICY_STAGES, ROW_SCORERS, ROWS, Recipe, StageContext

__all__ = ["run_pipeline", "scorers_stage_for"]


def _context(recipe: Recipe, run: RunDir, preset, clips, executor, progress, seed, log):
    root = run.root
    policy_dirs = {row: root / f"policies{recipe.dir_suffix}" / row for row in ROWS}
    policy_dirs["baseline"] = root / f"policies{recipe.dir_suffix}" / "pretrained"
    return StageContext(
        root=root,
        preset=preset,
        stage=run.stage,
        info=run.info,
        train_configs=clips.train_configs,
        frame_size=clips.frame_size,
        scorer_dirs=S.scorer_dirs(root),
        policy_dirs=policy_dirs,
        data_dir=root / f"policy_data{recipe.dir_suffix}",
        executor=executor,
        progress=progress,
        seed=seed,
        log=log,
    )


def _evaluation(recipe: Recipe, ctx: StageContext, preset, clips) -> S.Evaluation:
    def resolved(path: Path | None) -> str | None:
        return None if path is None else str(path.resolve())

    factories = {
        row: recipe.agent_factory(
            resolved(ctx.policy_dirs[row]), resolved(scorer and ctx.scorer_dirs[scorer])
        )
        for row, scorer in ROW_SCORERS
    }
    return S.Evaluation(
        routes=make_routes(clips.held_out, preset.n_routes, duration_s=preset.route_seconds),
        seeds=list(range(preset.n_seeds)),
        rollout=recipe.rollout_config(ctx),
        factories=factories,
    )


def _report_inputs(recipe: Recipe, ctx: StageContext, preset, clips, ev: S.Evaluation, sinfo):
    """The report's notes and the run facts for ``results.json``'s config."""
    policy_config, recipe_notes = recipe.describe(ctx)
    notes = [
        f"{len(ev.routes)} routes x {len(ev.seeds)} seed(s): routes are (held-out scenario "
        f"configuration, seed) pairs over {clips.held_out} (the collected dataset's val split).",
        *recipe_notes,
        f"Fine-tuning: {preset.finetune_epochs} epochs at lr {preset.finetune_lr:g} for each row.",
    ]
    extra = {
        "manifest": str(clips.manifest),
        "train_configs": clips.train_configs,
        "held_out_configs": clips.held_out,
        "frame_size": clips.frame_size,
        "policy_config": policy_config,
        "open_loop": sinfo.get("open_loop"),
        "finetune_data": ctx.info("finetune_data"),
    }
    return notes, extra


def scorers_stage_for(run: RunDir, scorers: str, preset, clips, seed: int, progress: bool):
    """The scorers stage's function for ``scorers`` (``"train"``, ``"shipped"``, a shipped
    scorer's name or a `vlaad train` run directory: `S.scorers_source`); refuses a run directory
    whose scorers came from another source, unless they are redone."""
    name = S.scorers_source(scorers)
    if run.done("scorers"):
        info = run.info("scorers")
        had = {
            "shipped": (info.get("shipped") or {}).get("name"),
            "directory": info.get("directory"),
        }.get(info.get("source"))
        if had != name:
            was = "train" if had is None else had
            raise ValueError(
                f"{run.root} holds scorers from --scorers {was}; use another --out, or --redo "
                f"scorers to use --scorers {scorers}"
            )
    if name is not None:
        return lambda: S.shipped_scorers_stage(run.root, name)
    return lambda: S.scorers_stage(preset, run.root, clips.manifest, seed=seed, progress=progress)


def run_pipeline(
    preset: PipelinePreset,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    threads: int | None = None,
    manifest: str | os.PathLike | None = None,
    redo: str | None = None,
    progress: bool = True,
    seed: int = 0,
    executor: Any = None,
    log: Callable[[str], None] = print,
    policy: str = recipes.DEFAULT_RECIPE,
    scorers: str = "train",
) -> Path:
    """Run (or resume) the whole pipeline into ``out_dir``; returns the run directory.

    Args:
        preset: the sizes (`PRESETS`).
        out_dir: the run directory (stages already finished there are skipped).
        workers: local worker processes (default: the preset's).
        threads: torch threads of this process (default 1).
        manifest: an existing clip manifest instead of the collect stage.
        redo: re-run this stage and all later ones.
        progress: tqdm bars and per-epoch lines.
        seed: seed of collection, training and the policy data.
        executor: any ``executor(fn, items)`` (e.g. ``vlaad_plugin.executors.RayExecutor``)
            for collection, demonstrations and closed-loop episodes; default: local processes.
        log: where stage lines go.
        policy: the recipe of the policy stages (`vlaad_plugin.recipes.names()`: ``"tfpp"``,
            ``"sb3"``, ``"lerobot"``).
        scorers: ``"train"`` (the preset trains its own VLAAD and VLAAD-MIL scorers),
            ``"shipped"`` (`S.shipped_scorers_stage`: the heads of the default shipped scorer),
            a shipped scorer's name or a `vlaad train` run directory (its heads;
            `S.scorers_source`).
    """
    t_start = time.perf_counter()
    # One thread unless asked: the worker processes already use the cores, and on a busy 2-core
    # machine 2 torch threads made an epoch 10x slower (measured: 42 s vs 4 s).
    torch.set_num_threads(max(1, int(1 if threads is None else threads)))
    workers = int(workers or preset.workers)
    if workers < 1:
        raise ValueError(f"workers: expected an int >= 1, got {workers}")
    S.scorers_source(scorers)  # a bad --scorers fails before any stage runs
    root = Path(out_dir)
    recipe = recipes.get(policy)
    run = RunDir(root, preset, S.STAGES, redo, log)
    run.claim_policy(recipe.name, recipes.DEFAULT_RECIPE, POLICY_STAGES[0])
    pool = executor if executor is not None else LocalExecutor(workers)

    cinfo = run.stage(
        "collect",
        lambda: S.collect_stage(
            preset,
            root,
            manifest=manifest,
            seed=seed,
            workers=workers,
            executor=executor,
            progress=progress,
        ),
    )
    clips = S.ClipData.from_collect(cinfo)
    sinfo = run.stage("scorers", scorers_stage_for(run, scorers, preset, clips, seed, progress))
    ctx = _context(recipe, run, preset, clips, pool, progress, seed, log)
    for name in POLICY_STAGES:
        run.stage(name, functools.partial(getattr(recipe, name), ctx))

    ev = _evaluation(recipe, ctx, preset, clips)
    eval_path = root / "eval" / "records.json"
    run.stage(
        "evaluate",
        lambda: S.evaluate_stage(ev, eval_path, executor=pool, progress=progress),
    )
    shield = DiagnosisConfig.from_preset(preset, ev.rollout.control_hz)
    rows, dinfo = run_diagnosis(
        run, recipe, ctx, ev, eval_path, executor=pool, progress=progress, config=shield
    )
    notes, extra = _report_inputs(recipe, ctx, preset, clips, ev, sinfo)
    extra.update(workers=workers, seed=seed)
    if dinfo.get("rows"):
        extra["diagnosis"] = dinfo
    run.stage(
        "report",
        lambda: write_report(
            run,
            preset,
            rows,
            ev,
            ctx.scorer_dirs,
            policy=recipe.name,
            notes=notes,
            extra=extra,
            t_start=t_start,
        ),
    )
    finalise_timings(run)
    return root
