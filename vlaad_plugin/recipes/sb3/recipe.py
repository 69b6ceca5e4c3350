"""The SB3 recipe: a Stable-Baselines3 PPO (``MlpPolicy`` on highway-env's ``Kinematics``
observation) in the pipeline, driving at the closed loop's control rate."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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
from vlaad_plugin.recipes.sb3 import stages
from vlaad_plugin.recipes.sb3.agent import SB3AgentFactory

__all__ = ["SB3Recipe"]

_DATA_FILE = "finetune.safetensors"


@dataclass(frozen=True)
class SB3Recipe:
    """A Stable-Baselines3 PPO behind `recipes.base.Recipe` (`vlaad demo --policy sb3`)."""

    name: str = "sb3"
    dir_suffix: str = "-sb3"

    def demos(self, ctx: StageContext) -> dict[str, Any]:
        return {
            "note": "expert demonstrations are collected inside the pretrain stage "
            "(recipes.sb3.finetune.collect_relabelled, beta 1: the expert drives)",
            "episodes": ctx.preset.demo_episodes * len(ctx.train_configs),
            "seconds": ctx.preset.demo_seconds,
        }

    def pretrain(self, ctx: StageContext) -> dict[str, Any]:
        p = ctx.preset
        return stages.sb3_pretrain(
            demo_episodes(
                ctx.train_configs, p.demo_episodes, p.demo_seconds, ctx.seed, DEMO_SEED_BASE
            ),
            ctx.policy_dirs["baseline"],
            epochs=p.pretrain_epochs,
            frame_size=ctx.frame_size,
            seed=ctx.seed,
            rates=ctx.rates,
        )

    def finetune_data(self, ctx: StageContext) -> dict[str, Any]:
        return stages.sb3_finetune_data(
            ctx.policy_dirs["baseline"],
            finetune_episodes(
                interleave_scenarios(ctx.train_configs), **finetune_set_sizes(ctx.preset, ctx.seed)
            ),
            ctx.data_dir / _DATA_FILE,
            frame_size=ctx.frame_size,
            rates=ctx.rates,
        )

    def finetune(self, ctx: StageContext) -> dict[str, Any]:
        check_paper_levers(ctx.preset, self.name)
        return stages.sb3_finetune_rows(
            ctx.policy_dirs["baseline"],
            ctx.data_dir / _DATA_FILE,
            ctx.policy_dirs,
            ctx.scorer_dirs,
            epochs=ctx.preset.finetune_epochs,
            lr=ctx.preset.finetune_lr,
            seed=ctx.seed,
            rates=ctx.rates,
        )

    def finetune_diagnosis(self, ctx: StageContext, rows) -> dict[str, Any]:
        """The diagnosis rows (`vlaad_plugin.recipes.diagnosis`), trained as the token rows."""
        return stages.sb3_finetune_diagnosis(
            ctx.policy_dirs["baseline"],
            ctx.data_dir / _DATA_FILE,
            rows,
            {row: row_dir(ctx, row) for row, _ in rows},
            ctx.scorer_dirs,
            epochs=ctx.preset.finetune_epochs,
            lr=ctx.preset.finetune_lr,
            seed=ctx.seed,
            rates=ctx.rates,
        )

    def rollout_config(self, ctx: StageContext) -> RolloutConfig:
        return RolloutConfig(frame_size=ctx.frame_size, control_hz=int(ctx.rates.control_hz))

    def agent_factory(self, policy_dir: str, scorer_dir: str | None) -> SB3AgentFactory:
        return SB3AgentFactory(policy_dir, scorer_dir)

    def describe(self, ctx: StageContext) -> tuple[dict[str, Any], list[str]]:
        finfo = ctx.info("finetune_data")
        pretrain_epochs = stages.PRETRAIN_EPOCH_FACTOR * ctx.preset.pretrain_epochs
        control_hz = int(ctx.rates.control_hz)
        notes = [
            "Policy: Stable-Baselines3 PPO (MlpPolicy 64-64, highway-env Kinematics observation, "
            f"{control_hz} Hz), behaviour-cloned ({pretrain_epochs} epochs at lr "
            f"{stages.PRETRAIN_LR:g}) on the privileged expert's demonstrations on the train-split "
            "configurations.",
            f"Fine-tuning set shared by the three fine-tuned rows: {finfo.get('rows')} "
            f"expert-labelled states ({finfo.get('policy_rows')} visited by the pretrained policy "
            "half of the time, DAgger beta 0.5); token rows: adapters.sb3.inject_risk, risk of "
            f"each token on the same states ({ctx.rates.frame_hz:g} Hz frames).",
            "Inputs (privileged: a state-based agent, not camera-driven): the Kinematics "
            "observation is the ground-truth presence, position and velocity of the ego and of "
            "the 4 nearest other road users (vehicles, stalled objects, pedestrians) ahead, "
            "relative to the ego and normalised; token rows add the risk, computed from the "
            "camera frames.",
        ]
        config = {
            "policy": self.name,
            "algorithm": "PPO",
            "net_arch": [64, 64],
            "observation": "Kinematics",
            "control_hz": control_hz,
            "pretrain_epochs": pretrain_epochs,
            "pretrain_lr": stages.PRETRAIN_LR,
        }
        return config, notes
