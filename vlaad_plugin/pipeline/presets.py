"""The pipeline's presets: the sizes of one `vlaad demo` run (smoke, quick, full)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vlaad_plugin.adapters.shield import SAFE_ACTIONS
from vlaad_plugin.closedloop.shield_metrics import (
    DEFAULT_BUDGET,
    DEFAULT_SHIELD_RULE,
    THRESHOLD_RULES,
)
from vlaad_plugin.policies.tfpp import MAX_FRAME_HISTORY
from vlaad_plugin.recipes.base import RISK_INPUTS
from vlaad_plugin.recipes.diagnosis import parse_rows
from vlaad_plugin.sim.oracle import MODELS as ORACLE_MODELS
from vlaad_plugin.strict import (
    StrictConfig,
    check_choice,
    check_float,
    check_int,
    check_optional_float,
)
from vlaad_plugin.windows import MAX_RISK_HISTORY

__all__ = ["DIAGNOSIS_FIELDS", "EVALUATION_FIELDS", "PRESETS", "PipelinePreset"]

# Preset fields that only change the evaluation: a run directory can be re-evaluated with them.
EVALUATION_FIELDS = ("n_routes", "n_seeds", "route_seconds", "workers")
# Preset fields that only change the diagnosis rows: the diagnosis stage and the report re-run.
DIAGNOSIS_FIELDS = (
    "rows",
    "shield_rule",
    "shield_budget",
    "shield_action",
    "shield_hold_s",
    "shield_oracle",
)


@dataclass(frozen=True)
class PipelinePreset(StrictConfig):
    """Sizes of one pipeline preset.

    Attributes:
        name: preset name.
        collect: ``vlaad_plugin.collect`` preset name; ``collect_overrides`` change its fields.
        collect_overrides: ``CollectConfig`` fields to change (as ``(name, value)`` pairs).
        scorer: ``"embedded"`` (the offline default backbone) or ``"tiny"`` (tests).
        backbone_steps: backbone training budget in optimiser steps.
        head_epochs: head-training epochs.
        policy: ``"small"`` (128 px TF++-style policy sized for a 2-core CPU), ``"default"``
            or ``"tiny"``.
        demo_episodes: expert episodes per training configuration for pre-training.
        demo_seconds: length of each demonstration episode.
        pretrain_epochs: behaviour-cloning epochs of the pretrained checkpoint.
        finetune_demo_episodes: fresh expert episodes (over the training configurations) in the
            fine-tuning set.
        dagger_episodes: pretrained-policy episodes (expert-labelled) in the fine-tuning set.
        dagger_seconds: length of each DAgger episode.
        finetune_epochs: 5 (the paper); the same for the three fine-tuned rows.
        finetune_lr: 1e-4 (the paper).
        n_routes: evaluation routes (the paper: 20).
        n_seeds: evaluation seeds per route (the paper: 3).
        route_seconds: time budget of a route (None: the scenario's budget from its geometry,
            `vlaad_plugin.closedloop.routes.route_duration_s`).
        workers: default worker processes.
        risk_lr_scale: the token rows' ``risk_*`` parameters learn at ``finetune_lr`` times this
            (1.0: the paper; a lever of issue 15, TF++ recipe only).
        risk_input: what the token rows' risk encoder reads: ``"probability"`` (the paper) or
            ``"logit"`` (a lever of issue 15, TF++ recipe only).
        risk_history: how many token values the token rows' risk encoder reads, a frame apart
            (1: the paper, the current risk; ``H``: the last H, a lever of issue 15, TF++ recipe
            only; `vlaad_plugin.windows.TickHistory`).
        policy_frames: camera frames the TF++ policy sees per tick, a frame apart, oldest first
            (1: TF++, the current frame; ``F``: a lever of issue 15 that needs its own pretrained
            checkpoint; `vlaad_plugin.policies.tfpp.TFPPConfig.frame_history`).
        finetune_seed_offset: added to the fine-tune's shuffling and dropout seed (0: the
            pretrained checkpoint's recorded seed, which every fine-tuned row shares; ``k``: a
            lever of issue 15 that draws another order, TF++ recipe only).
        risk_weight: the token rows weight each fine-tuning state's loss ``1 + risk_weight * r``
            by the row's own risk r, normalised to mean 1 (0: the paper, every state the same; a
            lever of issue 15, TF++ recipe only; the no-token row stays unweighted).
        rows: the optional diagnosis rows to run (`vlaad_plugin.recipes.diagnosis.DIAGNOSIS_ROWS`:
            ``finetune_oracle``, ``finetune_placebo``, ``baseline_shield``,
            ``baseline_oracle_shield``); none by default (``vlaad demo --rows all`` adds them).
        shield_rule: how the shield rows' thresholds are chosen on the training configurations:
            ``"budget"`` (the lowest threshold whose replayed shield overrides at most
            ``shield_budget`` of the calibration ticks), ``"youden"``, or ``"driven"`` (the
            budget rule's threshold, raised along a ladder until the shield *driven* on the
            calibration routes overrides at most ``shield_budget``)
            (`vlaad_plugin.pipeline.diagnosis.DiagnosisConfig`).
        shield_budget: the budget / driven rules' intervention budget, a fraction of ticks.
        shield_action: what the shield rows do while engaged
            (`vlaad_plugin.adapters.shield.SAFE_ACTIONS`): ``"brake"`` (the default; the agent's
            steering kept), ``"recover"`` (braking and steering back onto the route),
            ``"follow"`` (adaptive cruise on a forward sensor: hold the speed, brake for what is
            ahead, steer along the route) or ``"expert"`` (the privileged expert drives the
            engaged ticks: a fallback controller).
        shield_hold_s: the shield rows' minimum hold in seconds (at least one control tick),
            in the calibration and in the evaluated rows (0.5 s: 10 ticks at 20 Hz).
        shield_oracle: the oracle of the ``baseline_oracle_shield`` row and of its calibration
            (`vlaad_plugin.sim.oracle.MODELS`): ``"constant_velocity"`` (the default) or
            ``"lookahead"`` (highway-env's physics and drivers run 3 s ahead on a copy of the
            road, the ego holding its controls; recomputed at the token's frame rate) or
            ``"takeover"`` (the lookahead, and whether the privileged expert taking over at the
            next check would still avoid the contact: meant with ``shield_action="expert"``). The
            ``finetune_oracle`` row keeps the constant-velocity oracle its fine-tuning set
            recorded.
        notes: free-form notes.
    """

    name: str
    collect: str
    collect_overrides: tuple[tuple[str, Any], ...] = ()
    scorer: str = "embedded"
    backbone_steps: int = 150
    head_epochs: int = 50
    policy: str = "small"
    demo_episodes: int = 1
    demo_seconds: float = 12.0
    pretrain_epochs: int = 10
    finetune_demo_episodes: int = 5
    dagger_episodes: int = 5
    dagger_seconds: float = 6.0
    finetune_epochs: int = 5
    finetune_lr: float = 1e-4
    n_routes: int = 10
    n_seeds: int = 1
    route_seconds: float | None = 12.0
    workers: int = 2
    risk_lr_scale: float = 1.0
    risk_input: str = "probability"
    risk_history: int = 1
    policy_frames: int = 1
    finetune_seed_offset: int = 0
    risk_weight: float = 0.0
    rows: tuple[str, ...] = ()
    shield_rule: str = DEFAULT_SHIELD_RULE
    shield_budget: float = DEFAULT_BUDGET
    shield_action: str = "brake"
    shield_hold_s: float = 0.5
    shield_oracle: str = "constant_velocity"
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if isinstance(self.collect_overrides, dict):
            object.__setattr__(self, "collect_overrides", tuple(self.collect_overrides.items()))
        object.__setattr__(self, "notes", tuple(self.notes))
        object.__setattr__(self, "rows", parse_rows(self.rows))
        check_choice(self, "scorer", ("embedded", "tiny"))
        check_choice(self, "policy", ("small", "default", "tiny"))
        check_choice(self, "risk_input", RISK_INPUTS)
        check_choice(self, "shield_rule", THRESHOLD_RULES)
        check_float(self, "shield_budget", minimum=0.0, maximum=1.0)
        check_choice(self, "shield_action", tuple(SAFE_ACTIONS))
        check_float(self, "shield_hold_s", minimum=0.0, inclusive=False)
        check_choice(self, "shield_oracle", ORACLE_MODELS)
        check_float(self, "risk_lr_scale", minimum=0.0, inclusive=False)
        check_int(self, "risk_history", minimum=1, maximum=MAX_RISK_HISTORY)
        check_int(self, "policy_frames", minimum=1, maximum=MAX_FRAME_HISTORY)
        check_int(self, "finetune_seed_offset", minimum=0)
        check_float(self, "risk_weight", minimum=0.0)
        for name in (
            "head_epochs",
            "demo_episodes",
            "pretrain_epochs",
            "finetune_epochs",
            "n_routes",
            "n_seeds",
            "workers",
        ):
            check_int(self, name, minimum=1)
        for name in ("backbone_steps", "finetune_demo_episodes", "dagger_episodes"):
            check_int(self, name, minimum=0)
        for name in ("demo_seconds", "dagger_seconds", "finetune_lr"):
            check_float(self, name, minimum=0.0, inclusive=False)
        check_optional_float(self, "route_seconds", minimum=0.0, inclusive=False)
        if self.finetune_demo_episodes + self.dagger_episodes < 1:
            raise ValueError(
                "PipelinePreset: the fine-tuning set needs at least one episode, got 0"
            )

    def to_dict(self) -> dict[str, Any]:
        """Every field as JSON types; ``collect_overrides`` as a dict."""
        d = super().to_dict()
        d["collect_overrides"] = dict(self.collect_overrides)
        return d


PRESETS: dict[str, PipelinePreset] = {
    # Tests / CI: the collection's smoke preset, tiny models, two 3-second routes; fine-tuning
    # still runs its 5 epochs.
    "smoke": PipelinePreset(
        name="smoke",
        collect="smoke",
        scorer="tiny",
        backbone_steps=2,
        head_epochs=2,
        policy="tiny",
        demo_episodes=1,
        demo_seconds=3.0,
        pretrain_epochs=1,
        finetune_demo_episodes=1,
        dagger_episodes=1,
        dagger_seconds=1.0,
        n_routes=2,
        n_seeds=1,
        route_seconds=3.0,
        workers=1,
    ),
    # The README's run: 20 routes x 5 seeds with small models, routes long enough to reach each
    # scenario's hard part (budgets 18-29 s). Estimated ~17 minutes on 2 idle CPU cores (12.5 of
    # them evaluating 400 episodes; 8.1 minutes measured with 3 seeds of 12 s routes), ~23 at most
    # if every episode ran its whole budget. No diagnosis rows by default: `--rows all` adds 400
    # evaluation episodes, 20 calibration episodes and two fine-tunes (estimated +13-15 minutes
    # from the same per-episode cost, not measured), past the 20-minute budget.
    "quick": PipelinePreset(
        name="quick",
        collect="quick",
        backbone_steps=60,
        head_epochs=50,
        policy="small",
        demo_episodes=1,
        demo_seconds=12.0,
        pretrain_epochs=20,
        finetune_demo_episodes=5,
        dagger_episodes=5,
        dagger_seconds=6.0,
        n_routes=20,
        n_seeds=5,
        route_seconds=None,
        workers=2,
    ),
    # Paper scale: the full collection, full-length routes (20 x 3), the default policy.
    "full": PipelinePreset(
        name="full",
        collect="full",
        backbone_steps=2000,
        head_epochs=50,
        policy="default",
        demo_episodes=10,
        demo_seconds=30.0,
        pretrain_epochs=30,
        finetune_demo_episodes=50,
        dagger_episodes=50,
        dagger_seconds=20.0,
        n_routes=20,
        n_seeds=3,
        route_seconds=None,
        workers=8,
    ),
}
