"""The SB3 recipe (needs the ``[sb3]`` extra): a Stable-Baselines3 PPO in the pipeline.

- `finetune`: five-epoch fine-tuning of SB3 models with or without the token (`SB3FinetuneConfig`);
- `stages`: behaviour cloning on the expert, the shared fine-tuning set, the three rows;
- `agent`: the closed-loop agent and its factory;
- `recipe`: the pipeline stages (`SB3Recipe`).
"""

from vlaad_plugin.recipes.sb3.recipe import SB3Recipe

__all__ = ["RECIPE", "SB3Recipe"]

RECIPE = SB3Recipe()
