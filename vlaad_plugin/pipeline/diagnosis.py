"""The pipeline's ``diagnosis`` stage: the oracle / placebo / shield rows, when asked for.

It runs after ``evaluate`` (so a finished run can add the rows later, and the paper's four rows
are untouched), for the rows `PipelinePreset.rows` (or ``vlaad demo --rows``) names:

1. the recipe fine-tunes ``finetune_oracle`` / ``finetune_placebo`` exactly like its token rows
   (`Recipe.finetune_diagnosis`);
2. the shield thresholds are calibrated on the *training* configurations: the pretrained policy
   drives `calibration_routes` (train-split configurations, their own seeds) while the VLAAD-MIL
   token and the oracle watch (`vlaad_plugin.adapters.shield.TraceAgentFactory`); each
   threshold maximises Youden's J of "a collision within the horizon"
   (`vlaad_plugin.sim.oracle.DEFAULT_HORIZON_S`, 3 s;
   `vlaad_plugin.closedloop.shield_metrics.calibrate_thresholds`); no collision in those
   episodes, or no level better than chance (J <= 0): the documented fallback
   `FALLBACK_THRESHOLD`, marked ``fallback`` in the stage info;
3. the rows are evaluated on the evaluation routes and seeds; the placebo replays the
   ``finetune_vlaad_mil`` row's risk traces, deranged over the evaluation episodes;
4. the shield rows' intervention rate and false interventions (judged on the baseline row's
   twin episodes) go to the stage info (and results.json's ``config.diagnosis``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.adapters.shield import ShieldAgentFactory, TraceAgentFactory
from vlaad_plugin.closedloop.rollout import evaluate
from vlaad_plugin.closedloop.routes import Route, make_routes
from vlaad_plugin.closedloop.shield_metrics import (
    calibrate_thresholds,
    horizon_ticks,
    intervention_summary,
    shield_episode,
)
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pipeline.stages import read_records
from vlaad_plugin.recipes.base import Recipe, StageContext
from vlaad_plugin.recipes.diagnosis import (
    DIAGNOSIS_FINETUNE_ROWS,
    PLACEBO_DONOR_ROW,
    SHIELD_ROWS,
    SwappedTokenAgentFactory,
    row_dir,
    write_placebo_traces,
)
from vlaad_plugin.shield import ShieldConfig
from vlaad_plugin.sim.oracle import DEFAULT_HORIZON_S

__all__ = [
    "CALIBRATION_SEED_BASE",
    "FALLBACK_THRESHOLD",
    "calibration_routes",
    "calibrate_shields",
    "diagnosis_stage",
    "run_diagnosis",
]

CALIBRATION_SEED_BASE = 9_500_000
"""Route seeds of the calibration episodes (disjoint from evaluation routes and policy data)."""
FALLBACK_THRESHOLD = 0.5
"""The shield threshold when the calibration cannot choose one (no collision, or J <= 0)."""


def _resolved(path: Path | None) -> str | None:
    return None if path is None else str(Path(path).resolve())


def calibration_routes(train_configs: Sequence[str], preset: Any) -> list[Route]:
    """`preset.n_routes` routes over the training configurations, with their own seeds."""
    return make_routes(
        train_configs,
        preset.n_routes,
        duration_s=preset.route_seconds,
        seed_base=CALIBRATION_SEED_BASE,
    )


def calibrate_shields(
    recipe: Recipe, ctx: StageContext, rollout: Any, *, executor: Any, progress: bool
) -> dict[str, Any]:
    """Thresholds of the token and oracle shields from the pretrained policy's training-config
    episodes (see the module docstring)."""
    base = recipe.agent_factory(_resolved(ctx.policy_dirs["baseline"]), None)
    factory = TraceAgentFactory(
        base, _resolved(ctx.scorer_dirs["vlaad_mil"]), True, rollout.frame_stride
    )
    routes = calibration_routes(ctx.train_configs, ctx.preset)
    records = evaluate(
        {"calibration": factory}, routes, [0], rollout, executor=executor, progress=progress
    )["calibration"]
    found = calibrate_thresholds(records, ["token", "oracle"], horizon_ticks(rollout.control_hz))
    out: dict[str, Any] = {
        "routes": [r.name for r in routes],
        "collisions": sum(r["outcome"] == "collision" for r in records),
        "horizon_s": DEFAULT_HORIZON_S,
        "criterion": "max Youden J of 'collision within horizon_s' over calibration ticks",
    }
    for name, result in found.items():
        threshold = result["threshold"]
        out[name] = {
            **result,
            "used": FALLBACK_THRESHOLD if threshold is None else threshold,
            "fallback": threshold is None,
        }
    return out


def _factories(
    recipe: Recipe, ctx: StageContext, rows: Sequence[str], calibration: Mapping[str, Any], donor
) -> dict[str, Any]:
    mil_dir = _resolved(ctx.scorer_dirs["vlaad_mil"])
    factories: dict[str, Any] = {}
    for row, kind in DIAGNOSIS_FINETUNE_ROWS:
        if row in rows:
            inner = recipe.agent_factory(_resolved(row_dir(ctx, row)), mil_dir)
            traces = None
            if kind == "placebo":
                traces = str((ctx.root / "eval" / "placebo_traces.json").resolve())
                write_placebo_traces(donor(), traces, ctx.seed)
            factories[row] = SwappedTokenAgentFactory(inner, kind, traces)
    base = recipe.agent_factory(_resolved(ctx.policy_dirs["baseline"]), None)
    for row, kind in SHIELD_ROWS:
        if row in rows:
            config = ShieldConfig(threshold=float(calibration[kind]["used"]))
            factories[row] = ShieldAgentFactory(
                base, kind, config, scorer_dir=mil_dir if kind == "token" else None
            )
    return factories


def diagnosis_stage(
    recipe: Recipe,
    ctx: StageContext,
    ev: Any,
    rows: Sequence[str],
    *,
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    out_path: Path,
    executor: Any,
    progress: bool,
) -> dict[str, Any]:
    """Train, calibrate and evaluate the diagnosis ``rows``; their records go to ``out_path``.

    Args:
        recipe: the stack's recipe.
        ctx: the recipe's stage context.
        ev: the evaluation (`vlaad_plugin.pipeline.stages.Evaluation`): routes, seeds, rollout.
        rows: the diagnosis rows to run (`vlaad_plugin.recipes.diagnosis.parse_rows`).
        records: the evaluate stage's records (the placebo's donors, the shields' twins).
        out_path: where the rows' records are written.
        executor: ``executor(fn, items)`` for episodes.
        progress: progress bars.
    """
    info: dict[str, Any] = {"rows": list(rows)}
    if not rows:
        return info
    ft_rows = [(r, k) for r, k in DIAGNOSIS_FINETUNE_ROWS if r in rows]
    if ft_rows:
        info["finetune"] = recipe.finetune_diagnosis(ctx, ft_rows)
    calibration: dict[str, Any] = {}
    if any(r in rows for r, _ in SHIELD_ROWS):
        calibration = calibrate_shields(
            recipe, ctx, ev.rollout, executor=executor, progress=progress
        )
        info["shield_calibration"] = calibration
    factories = _factories(recipe, ctx, rows, calibration, lambda: records[PLACEBO_DONOR_ROW])
    out = evaluate(factories, ev.routes, ev.seeds, ev.rollout, executor=executor, progress=progress)
    for row, _ in SHIELD_ROWS:
        for rec in out.get(row, []):  # a key of its own: published results keep it
            rec["shield"] = shield_episode(rec)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_path, out)
    horizon = horizon_ticks(ev.rollout.control_hz)
    info["shield"] = {
        row: {
            "threshold": calibration[kind]["used"],
            **intervention_summary(out[row], records.get("baseline"), horizon),
        }
        for row, kind in SHIELD_ROWS
        if row in out
    }
    info["episodes"] = sum(len(v) for v in out.values())
    return info


def run_diagnosis(
    run: RunDir,
    recipe: Recipe,
    ctx: StageContext,
    ev: Any,
    eval_path: Path,
    *,
    executor: Any,
    progress: bool,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """The ``diagnosis`` stage of a run (cached in ``run``) for the preset's rows.

    Returns:
        ``(records of every row: the evaluate stage's and the diagnosis rows', stage info)``.
    """
    out_path = run.root / "eval" / "diagnosis_records.json"
    info = run.stage(
        "diagnosis",
        lambda: diagnosis_stage(
            recipe,
            ctx,
            ev,
            ctx.preset.rows,
            records=read_records(eval_path),
            out_path=out_path,
            executor=executor,
            progress=progress,
        ),
    )
    rows = read_records(eval_path)
    if info.get("rows"):
        rows.update(read_records(out_path))
    return rows, info
