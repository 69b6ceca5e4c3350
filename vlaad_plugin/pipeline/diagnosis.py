"""The pipeline's ``diagnosis`` stage: the oracle / placebo / shield rows, when asked for.

It runs after ``evaluate`` (so a finished run can add the rows later, and the paper's four rows
are untouched), for the rows `PipelinePreset.rows` (or ``vlaad demo --rows``) names:

1. the recipe fine-tunes ``finetune_oracle`` / ``finetune_placebo`` exactly like its token rows
   (`Recipe.finetune_diagnosis`);
2. the shield thresholds are calibrated on the *training* configurations: the pretrained policy
   drives `calibration_routes` (train-split configurations, their own seeds) while the VLAAD-MIL
   token and the oracle watch (`vlaad_plugin.adapters.shield.TraceAgentFactory`; their traces
   are kept in ``eval/calibration_records.json``); `DiagnosisConfig.shield_rule` picks each
   threshold (`vlaad_plugin.closedloop.shield_metrics.calibrate_thresholds`, labels "a collision
   within the horizon", `vlaad_plugin.sim.oracle.DEFAULT_HORIZON_S` = 3 s):

   - ``"budget"`` (the default): the lowest threshold whose replayed shield (threshold,
     hysteresis, minimum hold) overrides at most `DiagnosisConfig.shield_budget` of the
     calibration ticks (10 %): the most recall that fits the budget. The default because the
     issue's shield target is stated at <= 10 % interventions, and because Youden's J weighs a
     false override no more than a missed tick: on TF++ quick it chose 0.025 (token) and 0.010
     (oracle), which overrode 70 % and 39 % of the evaluation ticks.
   - ``"youden"``: the level of max Youden's J (TPR - FPR over ticks).
   - ``"driven"``: the budget rule's replayed threshold starts an ascending ladder
     (`vlaad_plugin.closedloop.shield_metrics.driven_ladder`: it, then the calibration risk
     quantiles at 1 - budget/2, 1 - budget/4, ..., at most 6) that is *driven*: the shield
     (built as the shield rows are) drives the same calibration routes at each candidate in
     turn (`drive_ladder`), and the first whose driven intervention rate (interventions / ticks
     of the driven episodes' shield logs) is <= the budget is taken; none fits: the last, marked
     ``fallback``. A replayed shield under-counts: braking keeps the time to collision short and
     the shielded car outlives its unshielded twin (TF++ oracle shield: 9.9 % replayed, 30.2 %
     driven). The driven candidates (threshold, driven rate, episodes, collisions, ...) are
     recorded under ``driven`` in the stage info, their episodes in
     ``eval/calibration_driven_records.json``.

   No threshold (no level within the budget; for Youden no collision, or J <= 0): the documented
   fallback `FALLBACK_THRESHOLD`, marked ``fallback`` in the stage info;
3. the rows are evaluated on the evaluation routes and seeds; the placebo replays the
   ``finetune_vlaad_mil`` row's risk traces, deranged over the evaluation episodes;
4. the shield rows' intervention rate and false interventions (judged on the baseline row's
   twin episodes) go to the stage info (and results.json's ``config.diagnosis``), with each
   risk's closed-loop warning (`vlaad_plugin.closedloop.shield_metrics.warning_summary`: per-tick
   AUC / AP against "a collision within the horizon") on the calibration episodes
   (``shield_calibration``) and on the shield row's own evaluation episodes (``shield``);
5. one evaluation episode where a shield avoided its baseline twin's collision is replayed
   (rollouts are seeded and deterministic) with frames, for
   `vlaad_plugin.closedloop.figures.plot_shield_episode` (``plots/shield_episode_frames.png``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlaad_plugin import recipes
from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.adapters.shield import SAFE_ACTIONS, ShieldAgentFactory, TraceAgentFactory
from vlaad_plugin.closedloop.figures import avoided_collision, plot_shield_episode
from vlaad_plugin.closedloop.rollout import RolloutConfig, evaluate, run_episode
from vlaad_plugin.closedloop.routes import Route, make_routes
from vlaad_plugin.closedloop.shield_metrics import (
    DEFAULT_BUDGET,
    DEFAULT_SHIELD_RULE,
    THRESHOLD_RULES,
    calibrate_thresholds,
    horizon_ticks,
    intervention_summary,
    shield_episode,
    warning_summary,
)
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pipeline.stages import Evaluation, read_records, scorer_dirs
from vlaad_plugin.rates import DEFAULT_RATES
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
from vlaad_plugin.sim.oracle import BRAKE_HORIZON_S, DEFAULT_HORIZON_S
from vlaad_plugin.sim.oracle import MODELS as ORACLE_MODELS
from vlaad_plugin.strict import StrictConfig, check_choice, check_float, check_int

__all__ = [
    "CALIBRATION_SEED_BASE",
    "FALLBACK_THRESHOLD",
    "ORACLE_PERIOD_TICKS",
    "SHIELD_CRITERIA",
    "DiagnosisConfig",
    "calibration_routes",
    "calibrate_shields",
    "diagnosis_stage",
    "drive_ladder",
    "redraw_shield_episode",
    "replay_shield_episode",
    "run_diagnosis",
    "shield_factory",
]

ORACLE_PERIOD_TICKS = DEFAULT_RATES.frame_stride
"""The lookahead and takeover oracle shields recompute their risk every this many ticks (the
token's 4 Hz)."""
CALIBRATION_SEED_BASE = 9_500_000
"""Route seeds of the calibration episodes (disjoint from evaluation routes and policy data)."""
FALLBACK_THRESHOLD = 0.5
"""The shield threshold when the calibration cannot choose one (see the module docstring)."""
SHIELD_CRITERIA = {
    "youden": "max Youden J of 'collision within horizon_s' over calibration ticks",
    "budget": "lowest threshold whose replayed shield overrides <= budget of calibration ticks",
    "driven": "first threshold of a ladder from the budget rule's whose driven shield "
    "overrides <= budget of the driven calibration ticks",
}
"""Each shield rule's criterion, as recorded in results.json."""


@dataclass(frozen=True)
class DiagnosisConfig(StrictConfig):
    """How the diagnosis stage's shield rows pick and run their shield (module docstring, 2).

    Attributes:
        shield_rule: ``"budget"`` (default), ``"youden"`` or ``"driven"`` (the budget rule's
            threshold, raised along a ladder until the *driven* shield fits the budget; module
            docstring, 2; `vlaad_plugin.closedloop.shield_metrics.THRESHOLD_RULES`).
        shield_budget: the budget / driven rules' intervention budget, a fraction of
            calibration ticks.
        shield_min_hold_ticks: the shield's minimum hold, in the calibration replay and in the
            evaluated rows (`vlaad_plugin.shield.ShieldConfig.min_hold_ticks`).
        shield_action: the rows' safe action, a name in
            `vlaad_plugin.adapters.shield.SAFE_ACTIONS` (``"brake"``, ``"recover"``,
            ``"follow"``, ``"expert"``).
        shield_oracle: the oracle shield's model, in its calibration and its row
            (`vlaad_plugin.sim.oracle.MODELS`; the lookahead and takeover models recomputed at
            the token's frame rate, `ORACLE_PERIOD_TICKS`; the brake model on every tick's
            proposed action, over `vlaad_plugin.sim.oracle.BRAKE_HORIZON_S`).
    """

    shield_rule: str = DEFAULT_SHIELD_RULE
    shield_budget: float = DEFAULT_BUDGET
    shield_min_hold_ticks: int = DEFAULT_RATES.ticks(0.5)
    shield_action: str = "brake"
    shield_oracle: str = "constant_velocity"

    def __post_init__(self) -> None:
        check_choice(self, "shield_action", tuple(SAFE_ACTIONS))
        check_choice(self, "shield_oracle", ORACLE_MODELS)
        check_choice(self, "shield_rule", THRESHOLD_RULES)
        check_float(self, "shield_budget", minimum=0.0, maximum=1.0)
        check_int(self, "shield_min_hold_ticks", minimum=1)

    @classmethod
    def from_preset(cls, preset: Any, control_hz: float) -> DiagnosisConfig:
        """The shield settings of a `PipelinePreset` (its hold in seconds, as ticks at
        ``control_hz``; at least one)."""
        return cls(
            shield_rule=preset.shield_rule,
            shield_budget=preset.shield_budget,
            shield_action=preset.shield_action,
            shield_min_hold_ticks=max(1, round(preset.shield_hold_s * control_hz)),
            shield_oracle=preset.shield_oracle,
        )

    def oracle(self) -> tuple[tuple[str, Any], ...]:
        """The oracle shield's `OracleConfig` as ``(name, value)`` pairs (empty: the defaults)."""
        if self.shield_oracle == "constant_velocity":
            return ()
        if self.shield_oracle == "brake":  # a filter of every tick's proposal
            return (("model", "brake"), ("horizon_s", BRAKE_HORIZON_S), ("proposal", True))
        return (("model", self.shield_oracle), ("period_ticks", ORACLE_PERIOD_TICKS))

    def shield(self, threshold: float) -> ShieldConfig:
        """The rows' `ShieldConfig` at ``threshold``."""
        return ShieldConfig(threshold=float(threshold), min_hold_ticks=self.shield_min_hold_ticks)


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


def shield_factory(
    base: Any,
    kind: str,
    threshold: float,
    mil_dir: str | None,
    config: DiagnosisConfig,
    oracle: tuple[tuple[str, Any], ...] | None = None,
) -> ShieldAgentFactory:
    """The shield row of risk source ``kind`` (``"token"`` / ``"oracle"``) over the pretrained
    policy factory ``base`` at ``threshold``, as ``config`` runs it (its hold, safe action and
    oracle; ``oracle``: other `OracleConfig` pairs instead, e.g. a probe's)."""
    return ShieldAgentFactory(
        base,
        kind,
        config.shield(threshold),
        scorer_dir=mil_dir if kind == "token" else None,
        oracle=(config.oracle() if oracle is None else oracle) if kind == "oracle" else (),
        action=config.shield_action,
    )


def _driven_row(
    threshold: float,
    records: Sequence[Mapping[str, Any]],
    twins: Sequence[Mapping[str, Any]],
    horizon: int,
) -> dict[str, Any]:
    """One driven ladder candidate: its driven intervention rate and what the episodes did."""
    summary = intervention_summary(records, twins, horizon)
    return {
        "threshold": float(threshold),
        "rate": summary["intervention_rate"],
        "episodes": len(records),
        "collisions": sum(r["outcome"] == "collision" for r in records),
        "ticks": summary["ticks"],
        "interventions": summary["interventions"],
        "paired_intervention_rate": summary["paired_intervention_rate"],
        "unjudged_interventions": summary["unjudged_interventions"],
        "false_intervention_rate": summary["false_intervention_rate"],
    }


def drive_ladder(
    recipe: Recipe,
    ctx: StageContext,
    rollout: Any,
    routes: Sequence[Route],
    twins: Sequence[Mapping[str, Any]],
    ladders: Mapping[str, Sequence[float]],
    *,
    executor: Any,
    progress: bool,
    config: DiagnosisConfig,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, list[dict[str, Any]]]]:
    """Drive the ``"driven"`` rule's ladders on the calibration ``routes`` (seed 0).

    Each step drives, for every risk source still over the budget, its next candidate (all
    sources in one `evaluate`); a source stops at its first candidate whose driven intervention
    rate is <= ``config.shield_budget``, or at the end of its ladder.

    Args:
        recipe: the stack's recipe (the pretrained policy under the shield).
        ctx: the recipe's stage context.
        rollout: the rollout settings of the evaluation.
        routes: the calibration routes (`calibration_routes`), never the evaluation routes.
        twins: the unshielded calibration records of ``routes`` (the paired rates).
        ladders: per risk source (``"token"`` / ``"oracle"``), its ascending candidates.
        executor: ``executor(fn, items)`` for episodes.
        progress: progress bars.
        config: the shield (minimum hold) and the budget.

    Returns:
        ``(driven candidates per source: `_driven_row`, their episodes keyed "SOURCE@THRESHOLD")``.
    """
    base = recipe.agent_factory(_resolved(ctx.policy_dirs["baseline"]), None)
    mil_dir = _resolved(ctx.scorer_dirs["vlaad_mil"])
    horizon = horizon_ticks(rollout.control_hz)
    driven: dict[str, list[dict[str, Any]]] = {kind: [] for kind in ladders}
    episodes: dict[str, list[dict[str, Any]]] = {}
    for step in range(max((len(v) for v in ladders.values()), default=0)):
        todo = {
            kind: float(ladder[step])
            for kind, ladder in ladders.items()
            if step < len(ladder)
            and not (driven[kind] and driven[kind][-1]["rate"] <= config.shield_budget)
        }
        if not todo:
            break
        factories = {
            kind: shield_factory(base, kind, threshold, mil_dir, config)
            for kind, threshold in todo.items()
        }
        out = evaluate(factories, routes, [0], rollout, executor=executor, progress=progress)
        for kind, threshold in todo.items():
            driven[kind].append(_driven_row(threshold, out[kind], twins, horizon))
            episodes[f"{kind}@{threshold:.6g}"] = out[kind]
    return driven, episodes


def calibrate_shields(
    recipe: Recipe,
    ctx: StageContext,
    rollout: Any,
    *,
    executor: Any,
    progress: bool,
    config: DiagnosisConfig | None = None,
    sources: Sequence[str] = ("token", "oracle"),
) -> dict[str, Any]:
    """Thresholds of the token and oracle shields from the pretrained policy's training-config
    episodes (see the module docstring); the episodes go to ``eval/calibration_records.json``.

    ``sources``: the risk sources whose shield rows will run; the ``"driven"`` rule drives only
    their ladders (the others keep the ladder's start, with ``driven`` None).
    """
    config = config or DiagnosisConfig()
    base = recipe.agent_factory(_resolved(ctx.policy_dirs["baseline"]), None)
    factory = TraceAgentFactory(
        base,
        _resolved(ctx.scorer_dirs["vlaad_mil"]),
        True,
        rollout.frame_stride,
        oracle_config=config.oracle(),  # the shield's own oracle picks its threshold
    )
    routes = calibration_routes(ctx.train_configs, ctx.preset)
    records = evaluate(
        {"calibration": factory}, routes, [0], rollout, executor=executor, progress=progress
    )["calibration"]
    atomic_write_json(ctx.root / "eval" / "calibration_records.json", records)

    def thresholds(driven: Mapping[str, Any] | None = None) -> dict[str, dict[str, Any]]:
        return calibrate_thresholds(
            records,
            ["token", "oracle"],
            horizon_ticks(rollout.control_hz),
            rule=config.shield_rule,
            budget=config.shield_budget,
            min_hold_ticks=config.shield_min_hold_ticks,
            driven=driven,
        )

    found = thresholds()
    if config.shield_rule == "driven":
        ladders = {kind: found[kind]["ladder"] for kind in ("token", "oracle") if kind in sources}
        driven, episodes = drive_ladder(
            recipe,
            ctx,
            rollout,
            routes,
            records,
            ladders,
            executor=executor,
            progress=progress,
            config=config,
        )
        atomic_write_json(ctx.root / "eval" / "calibration_driven_records.json", episodes)
        found = thresholds(driven)
    out: dict[str, Any] = {
        "routes": [r.name for r in routes],
        "collisions": sum(r["outcome"] == "collision" for r in records),
        "horizon_s": DEFAULT_HORIZON_S,
        "criterion": SHIELD_CRITERIA[config.shield_rule],
        "config": config.to_dict(),
    }
    for name, result in found.items():
        threshold = result["threshold"]
        out[name] = {
            **result,
            "used": FALLBACK_THRESHOLD if threshold is None else threshold,
            # the driven rule's last candidate when none fits is used, but marked
            "fallback": threshold is None or not result.get("within_budget", True),
        }
    return out


def _factories(
    recipe: Recipe,
    ctx: StageContext,
    rows: Sequence[str],
    calibration: Mapping[str, Any],
    donor: Any,
    config: DiagnosisConfig,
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
            factories[row] = shield_factory(base, kind, calibration[kind]["used"], mil_dir, config)
    return factories


def replay_shield_episode(
    ev: Any,
    factories: Mapping[str, Any],
    records: Mapping[str, Sequence[Mapping[str, Any]]],
    out: Mapping[str, Sequence[Mapping[str, Any]]],
    path: Path,
    thresholds: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Replay, with frames, the episode a shield saved (`avoided_collision`) for the baseline
    and the shield row, and plot both strips over the risk trace at ``path`` (``thresholds``:
    the shield rows' thresholds, drawn as a line).

    Returns:
        What was drawn: ``row``, ``route``, ``seed``, whether each replay reproduced its
        evaluation record (``replay_matches``: km and outcome), ``path``; or a ``note``.
    """
    rows = {"baseline": list(records.get("baseline", [])), **{k: list(v) for k, v in out.items()}}
    found = avoided_collision({"rows": rows}, horizon_ticks=horizon_ticks(ev.rollout.control_hz))
    if found is None:
        return {"note": "no evaluation episode where a shield avoided its twin's collision"}
    row, rec, twin = found
    route = next(rt for rt in ev.routes if rt.name == rec["route"])
    cfg = ev.rollout.replace(record_frames=True)
    frames: dict[str, Any] = {}
    matches: dict[str, bool] = {}
    for name, factory, want in (
        ("baseline", ev.factories["baseline"], twin),
        (row, factories[row], rec),
    ):
        replay = run_episode(factory.build(), route, rec["seed"], cfg)
        frames["baseline" if name == "baseline" else "shielded"] = replay.pop("frames")
        matches[name] = bool(
            abs(replay["km"] - want["km"]) < 1e-6 and replay["outcome"] == want["outcome"]
        )
    plot_shield_episode(
        {"rows": rows},
        path,
        control_hz=cfg.control_hz,
        frames=frames,
        frame_stride=cfg.frame_stride,
        episode=found,
        threshold=(thresholds or {}).get(row),
    )
    return {
        "row": row,
        "route": rec["route"],
        "seed": rec["seed"],
        "replay_matches": matches,
        "path": str(path),
    }


def redraw_shield_episode(root: str | Path, path: str | Path | None = None) -> dict[str, Any]:
    """`replay_shield_episode` again from a finished run directory (its ``results.json``).

    The agents are rebuilt from the run's checkpoints and the thresholds it recorded, so the
    figure can be redrawn (e.g. for ``docs/``) without re-running the stage. ``path`` defaults
    to ``ROOT/plots/shield_episode_frames.png``.
    """
    root = Path(root)
    results = json.loads((root / "results.json").read_text())
    recipe = recipes.get(results.get("policy", "tfpp"))
    diag = results["config"]["diagnosis"]
    config = DiagnosisConfig.from_dict(
        diag["shield_calibration"].get("config", {"shield_rule": "youden"})
    )
    policies = root / f"policies{recipe.dir_suffix}"
    base = recipe.agent_factory(_resolved(policies / "pretrained"), None)
    mil_dir = _resolved(scorer_dirs(root)["vlaad_mil"])
    factories = {
        row: shield_factory(base, kind, diag["shield"][row]["threshold"], mil_dir, config)
        for row, kind in SHIELD_ROWS
        if row in results["rows"]
    }
    ev = Evaluation(
        routes=[Route.from_dict(r) for r in results["routes"]],
        seeds=results["seeds"],
        rollout=RolloutConfig.from_dict(results["config"]["rollout"]),
        factories={"baseline": recipe.agent_factory(_resolved(policies / "pretrained"), None)},
    )
    rows = results["rows"]
    thresholds = {row: diag["shield"][row]["threshold"] for row in factories}
    path = Path(path) if path is not None else root / "plots" / "shield_episode_frames.png"
    shielded = {row: rows[row] for row in factories}
    return replay_shield_episode(ev, factories, rows, shielded, path, thresholds)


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
    config: DiagnosisConfig | None = None,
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
        config: the shield rule (None: `DiagnosisConfig()`).
    """
    config = config or DiagnosisConfig()
    info: dict[str, Any] = {"rows": list(rows)}
    if not rows:
        return info
    ft_rows = [(r, k) for r, k in DIAGNOSIS_FINETUNE_ROWS if r in rows]
    if ft_rows:
        info["finetune"] = recipe.finetune_diagnosis(ctx, ft_rows)
    calibration: dict[str, Any] = {}
    if any(r in rows for r, _ in SHIELD_ROWS):
        calibration = calibrate_shields(
            recipe,
            ctx,
            ev.rollout,
            executor=executor,
            progress=progress,
            config=config,
            sources=[kind for row, kind in SHIELD_ROWS if row in rows],
        )
        info["shield_calibration"] = calibration
    factories = _factories(
        recipe, ctx, rows, calibration, lambda: records[PLACEBO_DONOR_ROW], config
    )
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
            # the watched risk against the row's own collisions (an engaged shield changes them)
            "warning": warning_summary(out[row], "risk", horizon),
        }
        for row, kind in SHIELD_ROWS
        if row in out
    }
    if info["shield"]:
        shielded = {row: out[row] for row in info["shield"]}
        path = ctx.root / "plots" / "shield_episode_frames.png"
        thresholds = {row: s["threshold"] for row, s in info["shield"].items()}
        info["shield_episode"] = replay_shield_episode(
            ev, factories, records, shielded, path, thresholds
        )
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
    config: DiagnosisConfig | None = None,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """The ``diagnosis`` stage of a run (cached in ``run``) for the preset's rows.

    Args:
        config: the shield rule (None: `DiagnosisConfig()`, the budget rule at 10 %).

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
            config=config,
        ),
    )
    rows = read_records(eval_path)
    if info.get("rows"):
        rows.update(read_records(out_path))
    return rows, info
