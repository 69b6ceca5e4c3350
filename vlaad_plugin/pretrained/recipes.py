"""How each shipped scorer is made: its `vlaad collect` (or `vlaad collect-stock`) and
`vlaad train` flags, the heads that ship, and what its card says. `vlaad_plugin.pretrained.build`
runs a recipe; nothing else in the package imports this (it sits above collection, like the
build).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from vlaad_plugin import pretrained
from vlaad_plugin.collect import cli as collect_cli
from vlaad_plugin.collect import stock_envs
from vlaad_plugin.collect.config import CollectConfig
from vlaad_plugin.collect.stock_envs import StockCollectConfig

__all__ = ["HIGHWAY_CAMERAS", "HIGHWAY_EMBEDDED", "HIGHWAY_STOCK", "RECIPES", "Recipe"]

VARIANTS = ("--variants", "no_text,no_adapter,no_mil,full,anticipation,anticipation_mil")
SEEDS = ("--seeds", "3", "--seed", "0")


@dataclass(frozen=True)
class Recipe:
    """How one shipped scorer is made, and what its card says about it.

    Attributes:
        name: the shipped name (its folder under ``vlaad_plugin/pretrained/``).
        version: bumped whenever the shipped weights change.
        collector: the command that collects its data: ``"collect"`` (highway-Collide,
            `vlaad_plugin.collect.collect`) or ``"collect-stock"`` (highway-env's own envs,
            `vlaad_plugin.collect.stock_envs.collect_stock`).
        collect_args: the collector's flags (besides ``--out``/``--workers``).
        train_args: the `vlaad train` flags (besides ``--manifest``/``--out``/``--cache-dir``),
            ``--main`` among them: the head that is the scorer (`main_variant`).
        shipped_heads: seed-0 heads shipped in ``heads/`` (the main one first).
        about: the card's opening, after "The VLAAD scorer that ships with vlaad-plugin X:".
        frames: the card's sentence on the frames it was trained on.
        why: the card's paragraph on why `main_variant` is the token default.
        frames_limit: the card's "Known limits" line on cameras.
        determinism: what was checked about re-running the recipe.
    """

    name: str
    version: int
    collector: str
    collect_args: tuple[str, ...]
    train_args: tuple[str, ...]
    shipped_heads: tuple[str, ...]
    about: str
    frames: str
    why: str
    frames_limit: str
    determinism: str

    def __post_init__(self) -> None:
        if self.collector not in _COLLECTORS:
            raise ValueError(f"Recipe {self.name!r}: collector must be one of "
                             f"{sorted(_COLLECTORS)}, got {self.collector!r}")  # fmt: skip
        if self.train_args.count("--main") != 1 or self.train_args[-1] == "--main":
            raise ValueError(f"Recipe {self.name!r}: train_args must name one --main VARIANT")
        if self.shipped_heads[:1] != (self.main_variant,):
            raise ValueError(
                f"Recipe {self.name!r}: shipped_heads must start with the main head "
                f"{self.main_variant!r}, got {self.shipped_heads}"
            )

    @property
    def main_variant(self) -> str:
        """The head that is the scorer: the value of ``--main`` in `train_args`."""
        return self.train_args[self.train_args.index("--main") + 1]

    @property
    def command(self) -> str:
        """The command that reproduces the shipped scorer."""
        name = "" if self.name == pretrained.DEFAULT else f" --name {self.name}"
        return (
            f"python -m vlaad_plugin.pretrained.build{name} --out vlaad_plugin/pretrained/"
            f"{self.name} --work WORK"
        )

    @property
    def collect_command(self) -> str:
        """The command line that collects its data."""
        workers = " --workers 2" if self.collector == "collect" else ""
        return f"vlaad {self.collector} {' '.join(self.collect_args)}{workers}"

    def collect_config(self) -> CollectConfig | StockCollectConfig:
        """The config of `collect_args`, as the collector's command line builds it."""
        module = _COLLECTORS[self.collector]
        parser = argparse.ArgumentParser(prog=f"vlaad {self.collector}")
        module.add_arguments(parser)
        return module.config_from_args(parser.parse_args([*self.collect_args, "--out", "."]))


_COLLECTORS = {"collect": collect_cli, "collect-stock": stock_envs}

_TRAIN_HEADLINE = (
    "The token is read causally, frame by frame, so the streaming metrics on the test split "
    "decide (mean of 3 head seeds; the clip-level AUC below ranks VLAAD w/o MIL first, but "
    "clips are not what the policy sees):"
)
_SIM_ONLY = (
    "Frames: only the project's own 128 px top-down render (`vlaad_plugin.sim`). Stock "
    "highway-env renders, dash cams or other cameras are **not supported**; the token's "
    "foreign-frame check (`frame_stats` in config.json) warns on them (README 'Cameras')."
)
HIGHWAY_EMBEDDED = Recipe(
    name=pretrained.DEFAULT,
    version=1,
    collector="collect",
    collect_args=("--preset", "medium", "--seed", "0"),
    train_args=(*VARIANTS, *SEEDS, "--main", "no_adapter", "--threads", "1", "--quiet"),
    shipped_heads=("no_adapter", "full", "no_mil"),
    about=(
        "the offline embedded X-CLIP backbone (128 px, 8 frames, trained from scratch on caption "
        "alignment, then frozen) with the `no_adapter` head (VLAAD-MIL w/o adapter: a linear "
        "detector on the frozen video embedding, trained with BCE on LSE-pooled snippet bags), "
        "the variant with the best streaming window AUC and AP on the test split (table below). "
        "`heads/` also holds the paper's VLAAD (`no_mil`) and VLAAD-MIL (`full`) heads on the "
        "same backbone."
    ),
    frames="Frames: the project's own 128 px top-down sim render (`vlaad_plugin.sim`) at 4 Hz.",
    why=_TRAIN_HEADLINE,
    frames_limit=_SIM_ONLY,
    determinism=(
        "Training is deterministic for a fixed seed on CPU: two runs of this command (and an "
        "earlier two-step `vlaad train` run of the same recipe) gave bitwise equal values in "
        "every backbone and head tensor and the same tables; only the order of the metadata in "
        "the safetensors headers differs."
    ),
)
HIGHWAY_CAMERAS = Recipe(
    name="highway-cameras",
    version=1,
    collector="collect",
    collect_args=(
        "--preset",
        "large",
        "--seed",
        "0",
        "--camera",
        "mixed",
        "--set",
        "camera_scaling_range=[0.8,1.25]",
        "--set",
        "camera_centering_jitter=0.05",
    ),  # fmt: skip
    train_args=(
        *VARIANTS,
        *SEEDS,
        "--threads",
        "1",
        "--backbone-steps",
        "1500",
        "--backbone-objective",
        "oracle",
        "--main",
        "anticipation_mil",
        "--quiet",
    ),  # fmt: skip
    shipped_heads=("anticipation_mil", "full", "no_mil"),
    about=(
        "the offline embedded X-CLIP backbone (128 px, 8 frames; frames of other shapes are "
        "letterboxed), trained from scratch for 1500 steps on the oracle objective (the "
        "simulator's privileged risk at each causal window's last frame as a soft target, "
        "beside caption alignment; the scorer itself sees frames only), then frozen, with the "
        "`anticipation_mil` head (each causal window labelled by whether a collision follows "
        "within H, as LSE-pooled bags). It is trained on two cameras filming the same episodes: "
        "the project's own render and highway-env's stock viewer. `heads/` also holds the "
        "paper's VLAAD (`no_mil`) and VLAAD-MIL (`full`) heads on the same backbone."
    ),
    frames=(
        "Frames: every episode is filmed twice at 4 Hz, by the project's own 128 px top-down "
        "render (`vlaad_plugin.sim`) and by highway-env's stock viewer with the matching env's "
        "defaults (150 × 600 for highway and merge, 600 × 600 for roundabout and intersection), "
        "its scaling drawn log-uniformly from 0.8-1.25 × the stock value and its centring moved "
        "by up to ±0.05 per episode."
    ),
    why=(
        "`anticipation_mil` is the head of the oracle-objective recipe this scorer repeats "
        "(README 'Does the scorer warn?' and 'Cameras', `--main anticipation_mil`), fixed before "
        "this run; it was not picked on this run's test split, where another head may rank "
        "higher (mean of 3 head seeds, streaming metrics):"
    ),
    frames_limit=(
        "Frames: the project's 128 px render and highway-env's stock viewer (150 × 600 and "
        "600 × 600, at 0.8-1.25 × the stock scaling). Other cameras are **not supported**; the "
        "token's foreign-frame check (`frame_stats` in config.json: one family per camera) "
        "warns on them (README 'Cameras')."
    ),
    determinism=(
        "Training is deterministic for a fixed seed on CPU: a second run of this recipe's "
        "training (another embedding cache, later code) gave bitwise equal values in every "
        "backbone and head tensor and the same tables."
    ),
)
HIGHWAY_STOCK = Recipe(
    name="highway-stock",
    version=1,
    collector="collect-stock",
    collect_args=(
        "--train-seeds",
        "3000",
        "96",
        "--val-seeds",
        "4000",
        "24",
        "--test-seeds",
        "5000",
        "24",
    ),  # fmt: skip
    train_args=(
        "--backbone",
        HIGHWAY_CAMERAS.name,
        "--main",
        "anticipation_mil",
        *VARIANTS,
        *SEEDS,
        "--threads",
        "2",
        "--quiet",
    ),
    shipped_heads=("anticipation_mil", "full", "no_mil"),
    about=(
        f"the frozen backbone of `{HIGHWAY_CAMERAS.name}` (the offline embedded X-CLIP, 128 px, "
        "8 frames, frames of other shapes letterboxed) with `anticipation_mil` heads trained on "
        "highway-env's own registered envs (`highway-fast-v0`, `merge-v0`, `roundabout-v0`, "
        '`intersection-v0`, as `gym.make(env_id, render_mode="rgb_array")` gives them): their '
        "roads, their traffic and their viewer. It is the scorer for a plain highway-env agent's "
        "own frames; for the project's render load `highway-embedded`. `heads/` also holds the "
        "paper's VLAAD (`no_mil`) and VLAAD-MIL (`full`) heads on the same backbone."
    ),
    frames=(
        "Frames: each env's own `render()` at 4 Hz with its stock viewer settings (150 × 600 "
        "for highway-fast and merge, 600 × 600 for roundabout and intersection); the ego is "
        "highway-env's `IDMVehicle` with lapses in every episode of every split."
    ),
    why=(
        "`anticipation_mil` is the head of the recipe whose backbone this scorer reuses "
        f"(`{HIGHWAY_CAMERAS.name}`), fixed before this run; it was not picked on this run's "
        "test split (mean of 3 head seeds, streaming metrics):"
    ),
    frames_limit=(
        "Frames: the four stock envs' own viewer at its default settings (150 × 600, 600 × "
        "600). Other scalings, other envs' scenes and other cameras are **not supported** (on "
        "the project's own render load `highway-embedded`): at 0.8 × and 1.25 × the default "
        "scaling roundabout-v0 and intersection-v0 fall to a pre-impact AUC of 0.51-0.59 "
        "(highway-fast and merge 0.66-0.75; 24 episodes each), and heads trained over that "
        "range did not recover them (README 'Cameras'). The token's foreign-frame check "
        "(`frame_stats` in config.json: one family per frame size) warns on other frame sizes "
        "and colours; it does not notice a scaling change."
    ),
    determinism=(
        "The collection is deterministic: a fresh `vlaad collect-stock` of one seed per env "
        "and split gave the same records and the same clip bytes as this collection, which "
        "was made in two runs (two env pairs, train and validation seeds) joined in the "
        "command's episode order, its test seeds added by `--resume`. Training is deterministic "
        "for a fixed seed on CPU: an earlier run (3 heads, 1 seed, before the test seeds were "
        "collected) gave the shipped head's tensors, threshold and frame statistics bitwise equal."
    ),
)
RECIPES = {r.name: r for r in (HIGHWAY_EMBEDDED, HIGHWAY_CAMERAS, HIGHWAY_STOCK)}
"""The shipped scorers' recipes, by name."""
