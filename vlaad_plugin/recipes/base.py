"""The `Recipe` protocol: what one policy stack does for the pipeline, and what it is handed.

The pipeline (`vlaad_plugin.pipeline`) runs the same stages for every stack; the four policy
stages (``demos``, ``pretrain``, ``finetune_data``, ``finetune``) and the closed-loop agents are
the recipe's. Each stage method takes a `StageContext` and returns the stage's JSON-able info
(stored in the run directory's ``stages.json``; a finished stage is not run again).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from vlaad_plugin.adapters.tfpp import RISK_INPUTS  # the TF++ adapter's risk inputs
from vlaad_plugin.closedloop.report import ROWS
from vlaad_plugin.closedloop.rollout import RolloutConfig
from vlaad_plugin.rates import DEFAULT_RATES, Rates

__all__ = [
    "DEMO_SEED_BASE",
    "FINETUNE_ROWS",
    "FINETUNE_SEED_BASE",
    "POLICY_STAGES",
    "RISK_INPUTS",
    "ROWS",
    "ROW_SCORERS",
    "Recipe",
    "check_paper_levers",
    "Episode",
    "StageContext",
    "demo_episodes",
    "finetune_episodes",
    "finetune_set_sizes",
    "stored_rates",
]

POLICY_STAGES = ("demos", "pretrain", "finetune_data", "finetune")
DEMO_SEED_BASE = 8_000_000  # policy demonstrations (disjoint from collect and route seeds)
FINETUNE_SEED_BASE = 8_500_000
# The three fine-tuned rows and the scorer of their token (None: the w/o-VLAAD control).
FINETUNE_ROWS: tuple[tuple[str, str | None], ...] = (
    ("finetune_no_token", None),
    ("finetune_vlaad", "vlaad"),
    ("finetune_vlaad_mil", "vlaad_mil"),
)
ROW_SCORERS: tuple[tuple[str, str | None], ...] = (("baseline", None), *FINETUNE_ROWS)


def check_paper_levers(preset: Any, stack: str) -> None:
    """Refuse the issue-15 levers (`PipelinePreset.risk_lr_scale`, ``risk_input``,
    ``risk_history``, ``policy_frames``, ``finetune_seed_offset``, ``risk_weight``) for a stack
    that does not implement them: never a silent fall-back to the paper's recipe."""
    paper_recipe = (
        ("risk_lr_scale", 1.0),
        ("risk_input", "probability"),
        ("risk_history", 1),
        ("policy_frames", 1),
        ("finetune_seed_offset", 0),
        ("risk_weight", 0.0),
    )
    changed = [
        f"{name}={getattr(preset, name)!r}"
        for name, paper in paper_recipe
        if getattr(preset, name, paper) != paper
    ]
    if changed:
        raise ValueError(
            f"the {stack} recipe fine-tunes with the paper's recipe only; {', '.join(changed)} "
            "is implemented for --policy tfpp"
        )


def stored_rates(rates: Rates = DEFAULT_RATES) -> Rates:
    """The rates of data stored at the frame rate (one row per frame): a token stepped once per
    stored row takes every row (``frame_stride`` 1)."""
    return Rates(control_hz=rates.frame_hz, frame_hz=rates.frame_hz)


@dataclass(frozen=True)
class StageContext:
    """What the pipeline hands each recipe stage.

    Attributes:
        root: the run directory.
        preset: the `vlaad_plugin.pipeline.PipelinePreset` (sizes, epochs, lr).
        stage: ``stage(name, fn) -> info``: runs ``fn`` once (cached in the run directory).
        info: ``info(name) -> dict``: a finished stage's info.
        train_configs: the train split's scenario configurations (``"<scenario>/v<variant>"``).
        frame_size: the dataset's frame side in pixels.
        scorer_dirs: ``{"vlaad": dir, "vlaad_mil": dir}`` of the trained scorers.
        policy_dirs: ``{row: dir}`` of the recipe's checkpoints (``baseline``: the pretrained one).
        data_dir: where the recipe keeps its policy data.
        executor: ``executor(fn, items)`` for episodes (results in order).
        progress: progress bars and per-epoch lines.
        seed: the pipeline's seed.
        log: where stage lines go.
        rates: the closed loop's control and frame rates.
    """

    root: Path
    preset: Any
    stage: Callable[[str, Callable[[], Any]], dict[str, Any]]
    info: Callable[[str], dict[str, Any]]
    train_configs: list[str]
    frame_size: int
    scorer_dirs: Mapping[str, Path]
    policy_dirs: Mapping[str, Path]
    data_dir: Path
    executor: Any
    progress: bool
    seed: int
    log: Callable[[str], None]
    rates: Rates = DEFAULT_RATES

    @property
    def epoch_log(self) -> Callable[[str], None] | None:
        """Per-epoch lines go to ``log`` with progress on, nowhere otherwise."""
        return self.log if self.progress else None


def finetune_set_sizes(preset: Any, seed: int) -> dict[str, Any]:
    """The fine-tuning set's sizes and seeds, the same for every recipe (`finetune_episodes`'
    keyword arguments)."""
    return {
        "expert_episodes": preset.finetune_demo_episodes,
        "expert_seconds": preset.demo_seconds,
        "dagger_episodes": preset.dagger_episodes,
        "dagger_seconds": preset.dagger_seconds,
        "seed": seed,
        "seed_base": FINETUNE_SEED_BASE,
    }


@dataclass(frozen=True)
class Episode:
    """One policy-data episode of a recipe: where, with which seed, how long, who drives.

    Attributes:
        config_name: ``"<scenario>/v<variant>"``.
        seed: the env's reset seed.
        seconds: episode length.
        beta: share of the driving the expert does (1: an expert demonstration; below 1: a
            DAgger episode of the pretrained policy, mixed as the recipe does it).
    """

    config_name: str
    seed: int
    seconds: float
    beta: float = 1.0


def demo_episodes(
    configs: Sequence[str], episodes: int, seconds: float, seed: int, seed_base: int
) -> list[Episode]:
    """The expert demonstrations: ``episodes`` per configuration, episode-major order."""
    return [
        Episode(c, seed_base + 1000 * seed + 100 * e + k, seconds)
        for e in range(episodes)
        for k, c in enumerate(configs)
    ]


def finetune_episodes(
    configs: Sequence[str],
    *,
    expert_episodes: int,
    expert_seconds: float,
    dagger_episodes: int,
    dagger_seconds: float,
    seed: int,
    seed_base: int,
) -> list[Episode]:
    """The fine-tuning set's episodes: expert episodes (beta 1), then DAgger episodes (beta 0.5),
    each cycling over ``configs`` from the front (pass them interleaved over scenarios)."""
    plan = [(e, 1.0, expert_seconds, 0) for e in range(expert_episodes)]
    plan += [(e, 0.5, dagger_seconds, 500) for e in range(dagger_episodes)]
    return [
        Episode(configs[e % len(configs)], seed_base + offset + 1000 * seed + e, seconds, beta)
        for e, beta, seconds, offset in plan
    ]


class Recipe(Protocol):
    """One policy stack in the pipeline.

    Optional, for ``vlaad levers`` (`vlaad_plugin.pipeline.levers`; today the TF++ recipe's):
    ``finetune_rows(ctx, [(row, source)])`` fine-tunes named rows with ``ctx.preset``'s recipe,
    and ``risk_movement(policy_dir)`` says how far a checkpoint's risk weights moved.

    Attributes:
        name: the ``--policy`` value.
        dir_suffix: suffix of its run-directory folders (``policies<suffix>``,
            ``policy_data<suffix>``).
    """

    name: str
    dir_suffix: str

    def demos(self, ctx: StageContext) -> dict[str, Any]:
        """Expert demonstrations on the train configurations."""
        ...

    def pretrain(self, ctx: StageContext) -> dict[str, Any]:
        """Behaviour cloning -> ``ctx.policy_dirs["baseline"]``."""
        ...

    def finetune_data(self, ctx: StageContext) -> dict[str, Any]:
        """The fine-tuning set shared by the three fine-tuned rows."""
        ...

    def finetune(self, ctx: StageContext) -> dict[str, Any]:
        """The three fine-tuned rows (`FINETUNE_ROWS`), same data, epochs and lr."""
        ...

    def finetune_diagnosis(
        self, ctx: StageContext, rows: Sequence[tuple[str, str]]
    ) -> dict[str, Any]:
        """The diagnosis rows ``[(row, "oracle" | "placebo")]`` trained exactly as the token rows
        (same data, order, epochs, lr, seed; `vlaad_plugin.recipes.diagnosis`)."""
        ...

    def rollout_config(self, ctx: StageContext) -> RolloutConfig:
        """How its agents are driven in closed loop."""
        ...

    def agent_factory(self, policy_dir: str, scorer_dir: str | None) -> Any:
        """A picklable factory (``build() -> agent``) of one row's closed-loop agent."""
        ...

    def describe(self, ctx: StageContext) -> tuple[dict[str, Any], list[str]]:
        """``(policy config for results.json, report notes)`` once its stages ran."""
        ...
