"""`vlaad_plugin.recipes`: the registry and the shared `Recipe` protocol of every stack."""

from __future__ import annotations

import pytest

from vlaad_plugin import recipes
from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.recipes.base import (
    POLICY_STAGES,
    demo_episodes,
    finetune_episodes,
    finetune_set_sizes,
    stored_rates,
)


def test_registry_lists_the_valid_names_on_a_miss():
    assert recipes.names() == ("tfpp", "sb3", "lerobot")
    assert recipes.DEFAULT_RECIPE in recipes.names()
    with pytest.raises(ValueError, match=r"expected one of \('tfpp', 'sb3', 'lerobot'\)"):
        recipes.get("carla")


@pytest.mark.parametrize("name", ["tfpp", "sb3", "lerobot"])
def test_every_recipe_implements_the_protocol(name):
    recipe = recipes.get(name)
    assert recipe.name == name
    assert recipe.dir_suffix == ("" if name == "tfpp" else f"-{name}")
    for method in (*POLICY_STAGES, "rollout_config", "agent_factory", "describe"):
        assert callable(getattr(recipe, method)), method
    factory = recipe.agent_factory("/nowhere", None)
    assert isinstance(factory, CheckpointAgentFactory)
    assert factory.frame_stride == DEFAULT_RATES.frame_stride
    hash(factory)  # factories key the per-process agent cache


def test_shared_helpers():
    assert stored_rates().frame_stride == 1
    assert stored_rates().frame_hz == DEFAULT_RATES.frame_hz

    class Preset:
        finetune_demo_episodes, demo_seconds, dagger_episodes, dagger_seconds = 2, 3.0, 4, 1.0

    sizes = finetune_set_sizes(Preset(), 7)
    assert sizes["expert_episodes"] == 2 and sizes["dagger_episodes"] == 4 and sizes["seed"] == 7
    episodes = finetune_episodes(["a/v0", "b/v0", "c/v1"], **sizes)
    assert [e.beta for e in episodes] == [1.0, 1.0, 0.5, 0.5, 0.5, 0.5]
    assert [e.config_name for e in episodes] == ["a/v0", "b/v0", "a/v0", "b/v0", "c/v1", "a/v0"]
    assert len({e.seed for e in episodes}) == 6 and {e.seconds for e in episodes} == {1.0, 3.0}
    demos = demo_episodes(["a/v0", "b/v0"], 2, 3.0, 7, 100)
    assert [(e.config_name, e.seed - 7100) for e in demos] == [
        ("a/v0", 0),
        ("b/v0", 1),
        ("a/v0", 100),
        ("b/v0", 101),
    ]
