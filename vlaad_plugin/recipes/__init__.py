"""One recipe per policy stack: its data, pretraining, fine-tuning set, fine-tune and agent.

```python
from vlaad_plugin import recipes

recipe = recipes.get("sb3")      # an unknown name lists the valid ones
```

A new stack is one new folder here (a sub-package defining ``RECIPE``, a `base.Recipe`) and its
line in `RECIPES`.
"""

from __future__ import annotations

import importlib

from vlaad_plugin.recipes.base import Recipe

__all__ = ["DEFAULT_RECIPE", "RECIPES", "Recipe", "get", "names"]

# name -> sub-package defining RECIPE. Imported on first use: the SB3 and LeRobot stacks need
# their optional extras ([sb3], [lerobot]).
RECIPES: dict[str, str] = {
    "tfpp": "vlaad_plugin.recipes.tfpp",
    "sb3": "vlaad_plugin.recipes.sb3",
    "lerobot": "vlaad_plugin.recipes.lerobot",
}
DEFAULT_RECIPE = "tfpp"


def names() -> tuple[str, ...]:
    """The registered recipe names."""
    return tuple(RECIPES)


def get(name: str) -> Recipe:
    """The recipe registered as ``name``."""
    if name not in RECIPES:
        raise ValueError(f"policy: expected one of {names()}, got {name!r}")
    return importlib.import_module(RECIPES[name]).RECIPE
