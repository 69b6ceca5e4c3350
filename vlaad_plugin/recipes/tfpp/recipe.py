"""The TF++ recipe: the TF++-style policy in the pipeline.

- ``demos``: expert demonstrations on the *training* scenario configurations with hindsight
  labels (`vlaad_plugin.recipes.tfpp.demos`);
- ``pretrain``: behaviour cloning -> the pretrained checkpoint;
- ``finetune_data``: fresh expert demonstrations + DAgger states driven by the pretrained policy
  and labelled by the expert's plan;
- ``finetune``: 5 epochs at lr 1e-4 from the pretrained checkpoint, without the token, with the
  VLAAD token, with the VLAAD-MIL token (same data, epochs and lr);
- ``finetune_diagnosis`` (the pipeline's ``diagnosis`` stage, when asked): the same fine-tune fed
  the oracle risk or the placebo (`vlaad_plugin.recipes.diagnosis`);
- ``finetune_rows`` / ``risk_movement`` (``vlaad levers``, `vlaad_plugin.pipeline.levers`): any
  rows fine-tuned with a changed recipe (``ctx.preset``'s risk lr scale, risk input, set sizes),
  and how far a checkpoint's risk weights moved.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlaad_plugin.adapters.tfpp import from_pretrained, is_risk_injected
from vlaad_plugin.closedloop.rollout import RolloutConfig
from vlaad_plugin.closedloop.routes import interleave_scenarios, parse_config_name
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.recipes.base import (
    DEMO_SEED_BASE,
    FINETUNE_ROWS,
    Episode,
    StageContext,
    demo_episodes,
    finetune_episodes,
    finetune_set_sizes,
    stored_rates,
)
from vlaad_plugin.recipes.diagnosis import diagnosis_risk, row_dir
from vlaad_plugin.recipes.tfpp.agent import TFPPAgentFactory
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset, compute_risk
from vlaad_plugin.recipes.tfpp.demos import DaggerTask, DemoTask, hindsight_demonstrations
from vlaad_plugin.recipes.tfpp.training import BCConfig, finetune, pretrain, risk_movement
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.token import RiskToken

__all__ = ["TFPPRecipe", "policy_config"]


def policy_config(preset: Any, frame_size: int) -> TFPPConfig:
    """The TF++-style policy of a preset (``preset.policy``: tiny, small or default; it sees
    ``preset.policy_frames`` frames per tick, 1 unless a lever says otherwise)."""
    # use_target_point: the route's target point 20 m ahead (sim.navigation.route_target_point)
    # sets the GRU's h0, as TF++'s target point; highway-env frames are world-aligned, so the
    # route's direction is hard to read from pixels alone.
    common = {"image_size": frame_size, "use_target_point": True}
    common["frame_history"] = preset.policy_frames
    if preset.policy == "tiny":
        return TFPPConfig.tiny(**common)
    if preset.policy == "small":
        return TFPPConfig.default(
            **common,
            encoder_channels=(16, 32, 48, 64),
            d_model=64,
            num_heads=4,
            num_layers=2,
            dim_feedforward=128,
        )
    return TFPPConfig.default(**common)


def _demo_task(ctx: StageContext, ep: Episode) -> DemoTask:
    scenario, variant = parse_config_name(ep.config_name)
    return DemoTask(
        scenario,
        variant,
        ep.seed,
        duration_s=ep.seconds,
        num_waypoints=policy_config(ctx.preset, ctx.frame_size).num_waypoints,
        frame_size=ctx.frame_size,
    )


def _stored_token(ctx: StageContext, scorer: str) -> RiskToken:
    """A token over a scorer for rows stored at the frame rate (one token step per row)."""
    return RiskToken(
        VLAADScorer.from_pretrained(ctx.scorer_dirs[scorer]),
        frame_stride=stored_rates(ctx.rates).frame_stride,
    )


def _source_risk(ctx: StageContext, data, source: str, cache: dict) -> dict[str, Any]:
    """A row's risk over ``data`` as `finetune`'s keyword: ``{"risk": (N,)}`` for ``"oracle"``
    / ``"placebo"`` (as the diagnosis rows; the VLAAD-MIL risk the placebo deranges is kept in
    ``cache``), ``{"token": RiskToken}`` for a scorer of ``ctx.scorer_dirs``."""
    if source in ("oracle", "placebo"):
        if source == "placebo" and "mil" not in cache:
            cache["mil"] = compute_risk(data, _stored_token(ctx, "vlaad_mil"))
        return {"risk": diagnosis_risk(source, data, mil_risk=cache.get("mil"), seed=ctx.seed)}
    if source not in ctx.scorer_dirs:
        raise ValueError(
            f"risk source {source!r} is not a scorer of the run ({sorted(ctx.scorer_dirs)}), "
            "'oracle', 'placebo' or None"
        )
    return {"token": _stored_token(ctx, source)}


def _finetune_row(
    ctx: StageContext, pretrained, data, row: str, *, detail: bool = False, **risk: Any
) -> dict[str, Any]:
    """One fine-tuned row (``token=`` or ``risk=``, neither: the control), saved to its dir;
    ``detail`` adds the data rows, the training config and the risk movement to its info."""
    t0 = time.perf_counter()
    policy, result = finetune(
        pretrained,
        data,
        epochs=ctx.preset.finetune_epochs,
        lr=ctx.preset.finetune_lr,
        log=ctx.epoch_log,
        # the issue-15 levers (paper defaults: 1.0, "probability", 1, 0, 0.0)
        risk_lr_scale=ctx.preset.risk_lr_scale,
        risk_input=ctx.preset.risk_input,
        risk_history=ctx.preset.risk_history,
        seed_offset=ctx.preset.finetune_seed_offset,
        risk_weight=ctx.preset.risk_weight if risk else 0.0,  # the no-token row: unweighted
        **risk,
    )
    policy.save_pretrained(row_dir(ctx, row))
    info = {
        "epochs": result.epochs,
        "steps": result.steps,
        "expected_steps": result.expected_steps,
        "final_loss": result.history[-1]["loss"],
        "seconds": time.perf_counter() - t0,
    }
    if detail:
        info.update(rows=len(data), train_config=result.config, history=result.history)
        if risk:
            info["risk_movement"] = risk_movement(policy)
    return info


@dataclass(frozen=True)
class TFPPRecipe:
    """The TF++-style policy (`vlaad_plugin.policies.tfpp`) behind `recipes.base.Recipe`."""

    name: str = "tfpp"
    dir_suffix: str = ""

    def demos(self, ctx: StageContext) -> dict[str, Any]:
        p = ctx.preset
        episodes = demo_episodes(
            ctx.train_configs, p.demo_episodes, p.demo_seconds, ctx.seed, DEMO_SEED_BASE
        )
        tasks = [_demo_task(ctx, ep) for ep in episodes]
        data, info = hindsight_demonstrations(tasks, executor=ctx.executor, progress=ctx.progress)
        data.save(ctx.data_dir / "demos.safetensors")
        return info

    def pretrain(
        self, ctx: StageContext, source: str | None = None, *, same_masks: bool = False
    ) -> dict[str, Any]:
        """Pretrain on the demonstrations -> ``ctx.policy_dirs["baseline"]``; ``source`` (the
        lever ``pretok``, `vlaad_plugin.pipeline.lever_spec`): with that risk input from the
        first step (`_source_risk`), ``same_masks``: cross-attention dropout off."""
        data = DrivingDataset.load(ctx.data_dir / "demos.safetensors")
        risk = None
        if source is not None:  # a token's risk computed causally over the demonstrations
            given = _source_risk(ctx, data, source, {})
            risk = given["risk"] if "risk" in given else compute_risk(data, given["token"])
        policy, result = pretrain(
            data,
            policy_config(ctx.preset, ctx.frame_size),
            epochs=ctx.preset.pretrain_epochs,
            config=BCConfig(seed=ctx.seed),
            seed=ctx.seed,
            log=ctx.epoch_log,
            risk=risk,
            same_masks=same_masks,
        )
        policy.save_pretrained(ctx.policy_dirs["baseline"])
        return {"rows": len(data), "history": result.history, "steps": result.steps}

    def finetune_data(self, ctx: StageContext, driver: Any = None) -> dict[str, Any]:
        """The fine-tuning set -> ``ctx.data_dir / "finetune.safetensors"``: expert episodes, then
        DAgger episodes driven by ``driver`` (an agent factory, `DaggerTask.agent`; None: the
        pretrained checkpoint without a token; the lever ``selfdagger``: a row's own)."""
        # The fine-tuning set draws its episodes from the front of this order: every scenario first.
        episodes = finetune_episodes(
            interleave_scenarios(ctx.train_configs),
            **finetune_set_sizes(ctx.preset, ctx.seed),
        )
        # Expert episodes get hindsight labels; in the DAgger ones the pretrained policy drives.
        experts = [_demo_task(ctx, ep) for ep in episodes if ep.beta == 1.0]
        if driver is None:
            driver = TFPPAgentFactory(str(ctx.policy_dirs["baseline"].resolve()))
        daggers = [DaggerTask(driver, _demo_task(ctx, ep)) for ep in episodes if ep.beta < 1.0]
        parts, info = [], {}
        for key, tasks in (("expert", experts), ("dagger", daggers)):
            if tasks:
                part, info[key] = hindsight_demonstrations(
                    tasks, executor=ctx.executor, progress=ctx.progress
                )
                parts.append(part)
        data = DrivingDataset.concat(parts)
        data.save(ctx.data_dir / "finetune.safetensors")
        info["rows"] = len(data)
        info["policy_rows"] = int((data["source"] == 1).sum())
        return info

    def finetune(self, ctx: StageContext) -> dict[str, Any]:
        data = DrivingDataset.load(ctx.data_dir / "finetune.safetensors")
        pretrained = TFPPStylePolicy.from_pretrained(ctx.policy_dirs["baseline"])
        out = {}
        for row, scorer in FINETUNE_ROWS:
            token = None if scorer is None else _stored_token(ctx, scorer)
            out[row] = _finetune_row(ctx, pretrained, data, row, token=token)
        return out

    def finetune_diagnosis(self, ctx: StageContext, rows) -> dict[str, Any]:
        """The diagnosis rows (``[(row, "oracle" | "placebo")]``), trained as the token rows."""
        data = DrivingDataset.load(ctx.data_dir / "finetune.safetensors")
        pretrained = TFPPStylePolicy.from_pretrained(ctx.policy_dirs["baseline"])
        out, cache = {}, {}
        for row, kind in rows:
            risk = _source_risk(ctx, data, kind, cache)["risk"]
            out[row] = _finetune_row(ctx, pretrained, data, row, risk=risk)
            out[row]["mean_risk"] = float(risk.mean())
        return out

    def finetune_rows(
        self, ctx: StageContext, rows: Sequence[tuple[str, str | None]]
    ) -> dict[str, Any]:
        """Fine-tune ``[(row, source)]`` from the pretrained checkpoint on ``ctx.data_dir``'s
        fine-tuning set with ``ctx.preset``'s recipe (the levers, `vlaad_plugin.pipeline.levers`).

        ``source``: None (the no-token control), a scorer of ``ctx.scorer_dirs`` (its token, as
        the token rows), or ``"oracle"`` / ``"placebo"`` (as the diagnosis rows). Each row's info
        adds its data rows, training config, per-epoch history and, for a risk row,
        `risk_movement`.
        """
        data = DrivingDataset.load(ctx.data_dir / "finetune.safetensors")
        pretrained = from_pretrained(ctx.policy_dirs["baseline"])  # (risk-injected: pretok)
        out, cache = {}, {}
        for row, source in rows:
            risk = _source_risk(ctx, data, source, cache) if source is not None else {}
            out[row] = _finetune_row(ctx, pretrained, data, row, detail=True, **risk)
        return out

    def risk_movement(self, policy_dir: str | Path) -> dict[str, float] | None:
        """`risk_movement` of a saved checkpoint (None: it has no risk input)."""
        policy = from_pretrained(policy_dir)
        return risk_movement(policy) if is_risk_injected(policy) else None

    def rollout_config(self, ctx: StageContext) -> RolloutConfig:
        return RolloutConfig(frame_size=ctx.frame_size)

    def agent_factory(self, policy_dir: str, scorer_dir: str | None) -> TFPPAgentFactory:
        return TFPPAgentFactory(policy_dir, scorer_dir)

    def describe(self, ctx: StageContext) -> tuple[dict[str, Any], list[str]]:
        finfo = ctx.info("finetune_data")
        notes = [
            "Policy data: expert demonstrations (hindsight labels = the expert's plan) on the "
            "train-split configurations; fine-tuning set shared by the three fine-tuned rows: "
            f"{finfo.get('rows')} rows ({finfo.get('policy_rows')} DAgger states of the pretrained "
            "policy labelled by the expert's plan).",
            "Inputs: the camera frame (top-down, ego-centred), the ego's speed, the navigation "
            "command (the planned exit, constant per episode) and the route's target point 20 m "
            "ahead (ego frame); token rows add the risk from the same frames. Fine-tuning runs with "
            "the decoder's cross-attention dropout off in every row (same dropout masks).",
        ]
        return policy_config(ctx.preset, ctx.frame_size).to_dict(), notes
