"""The LeRobot recipe: LeRobot's ACT (the real class, trained from scratch offline) in the pipeline."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from lerobot.policies.act.configuration_act import ACTConfig

from vlaad_plugin.closedloop.rollout import RolloutConfig
from vlaad_plugin.closedloop.routes import interleave_scenarios
from vlaad_plugin.recipes.base import (
    DEMO_SEED_BASE,
    StageContext,
    check_paper_levers,
    demo_episodes,
    finetune_episodes,
    finetune_set_sizes,
)
from vlaad_plugin.recipes.diagnosis import row_dir
from vlaad_plugin.recipes.lerobot import stages
from vlaad_plugin.recipes.lerobot.agent import (
    CHUNK_SIZE,
    MAX_IMAGE,
    STATE_NAMES,
    ACTAgentFactory,
    act_config,
)

__all__ = ["LeRobotRecipe"]

_ACT_FIELDS = (
    "chunk_size",
    "n_action_steps",
    "dim_model",
    "n_heads",
    "dim_feedforward",
    "n_encoder_layers",
    "n_decoder_layers",
    "latent_dim",
    "vision_backbone",
    "pretrained_backbone_weights",
)


def _roots(ctx: StageContext) -> dict[str, Any]:
    """The fine-tuning set, written once per risk (each token's, the oracle's, the placebo's)."""
    names = ("vlaad", "vlaad_mil", "oracle", "placebo")
    return {name: ctx.data_dir / f"finetune_{name}" for name in names}


@dataclass(frozen=True)
class LeRobotRecipe:
    """LeRobot's ``ACTPolicy`` behind `recipes.base.Recipe` (`vlaad demo --policy lerobot`)."""

    name: str = "lerobot"
    dir_suffix: str = "-lerobot"

    def demos(self, ctx: StageContext) -> dict[str, Any]:
        p = ctx.preset
        return stages.act_demos(
            demo_episodes(
                ctx.train_configs, p.demo_episodes, p.demo_seconds, ctx.seed, DEMO_SEED_BASE
            ),
            ctx.data_dir / "demos",
            frame_size=ctx.frame_size,
            executor=ctx.executor,
            progress=ctx.progress,
            rates=ctx.rates,
        )

    def pretrain(self, ctx: StageContext) -> dict[str, Any]:
        return stages.act_pretrain(
            ctx.data_dir / "demos",
            ctx.policy_dirs["baseline"],
            epochs=ctx.preset.pretrain_epochs,
            seed=ctx.seed,
            tiny=ctx.preset.policy == "tiny",
            log=ctx.epoch_log,
            rates=ctx.rates,
        )

    def finetune_data(self, ctx: StageContext) -> dict[str, Any]:
        return stages.act_finetune_data(
            ctx.policy_dirs["baseline"],
            finetune_episodes(
                interleave_scenarios(ctx.train_configs), **finetune_set_sizes(ctx.preset, ctx.seed)
            ),
            _roots(ctx),
            ctx.scorer_dirs,
            frame_size=ctx.frame_size,
            executor=ctx.executor,
            progress=ctx.progress,
            rates=ctx.rates,
            seed=ctx.seed,
        )

    def finetune(self, ctx: StageContext) -> dict[str, Any]:
        check_paper_levers(ctx.preset, self.name)
        return stages.act_finetune_rows(
            ctx.policy_dirs["baseline"],
            _roots(ctx),
            ctx.policy_dirs,
            epochs=ctx.preset.finetune_epochs,
            lr=ctx.preset.finetune_lr,
            seed=ctx.seed,
            log=ctx.epoch_log,
            rates=ctx.rates,
        )

    def finetune_diagnosis(self, ctx: StageContext, rows) -> dict[str, Any]:
        """The diagnosis rows (`vlaad_plugin.recipes.diagnosis`), trained as the token rows on
        the set's oracle / placebo copies."""
        roots = _roots(ctx)
        missing = [kind for _, kind in rows if not roots[kind].is_dir()]
        if missing:
            raise FileNotFoundError(
                f"no {missing} copy of the fine-tuning set (collected before the diagnosis rows); "
                "re-run it: vlaad demo --redo finetune_data"
            )
        return stages.act_finetune_rows(
            ctx.policy_dirs["baseline"],
            roots,
            {row: row_dir(ctx, row) for row, _ in rows},
            epochs=ctx.preset.finetune_epochs,
            lr=ctx.preset.finetune_lr,
            seed=ctx.seed,
            log=ctx.epoch_log,
            rates=ctx.rates,
            rows=list(rows),
        )

    def rollout_config(self, ctx: StageContext) -> RolloutConfig:
        return RolloutConfig(frame_size=ctx.frame_size, control_hz=int(ctx.rates.control_hz))

    def agent_factory(self, policy_dir: str, scorer_dir: str | None) -> ACTAgentFactory:
        return ACTAgentFactory(policy_dir, scorer_dir)

    def describe(self, ctx: StageContext) -> tuple[dict[str, Any], list[str]]:
        dinfo, pinfo = ctx.info("demos"), ctx.info("pretrain")
        finfo = ctx.info("finetune_data")
        side = min(ctx.frame_size, MAX_IMAGE)
        act = act_config(side, tiny=ctx.preset.policy == "tiny", rates=ctx.rates)
        hz, frame_hz = f"{ctx.rates.control_hz:g}", f"{ctx.rates.frame_hz:g}"
        notes = [
            f"Policy: LeRobot ACTPolicy (dim {act.dim_model}, ResNet-18 from scratch, {side} px "
            f"image + state {list(STATE_NAMES)}), queried at {frame_hz} Hz for chunks of "
            f"{CHUNK_SIZE} actions at {hz} Hz ({ctx.rates.frame_stride} executed); "
            f"behaviour-cloned {pinfo.get('epochs')} epochs at lr {stages.PRETRAIN_LR:g} on "
            f"{dinfo.get('query_states')} query states of the privileged expert's demonstrations "
            "on the train-split configurations.",
            f"Fine-tuning set shared by the three fine-tuned rows: {finfo.get('query_states')} "
            f"expert-labelled query states ({finfo.get('episodes')} episodes; "
            f"{finfo.get('policy_ticks')} of {finfo.get('ticks')} ticks driven by the pretrained "
            f"policy, DAgger beta 0.5 per {frame_hz} Hz chunk); token rows: "
            "adapters.lerobot.inject_risk, each token's causal risk on the same states as the last "
            "observation.state entry.",
            "Inputs: the camera image, the ego's own speed, heading and lane offset (relative to "
            "its lane, as a route planner localises it) and the route's target point; no ground "
            "truth of other actors (the front gap and relative speed are no longer in the state).",
        ]
        config = {
            "policy": self.name,
            "class": f"{ACTConfig.__module__}.ACTConfig",
            "act": {k: getattr(act, k) for k in _ACT_FIELDS},
            "image_side": side,
            "state_names": list(STATE_NAMES),
            "control_hz": int(ctx.rates.control_hz),
            "pretrain_epochs": pinfo.get("epochs"),
            "pretrain_lr": stages.PRETRAIN_LR,
            "batch_size": stages.BATCH_SIZE,
        }
        return config, notes
