"""The LeRobot recipe (needs the ``[lerobot]`` extra): LeRobot's ACT in the pipeline.

- `data`: highway-env demonstrations as local ``LeRobotDataset``s (`DemoConfig`);
- `finetune`: behaviour cloning and the five-epoch fine-tune (`FinetuneConfig`);
- `agent`: the closed-loop ACT agent and its factory;
- `stages`: demonstration / DAgger episodes, pretraining, the fine-tuning set, the three rows;
- `recipe`: the pipeline stages (`LeRobotRecipe`).
"""

from vlaad_plugin.recipes.lerobot.recipe import LeRobotRecipe

__all__ = ["RECIPE", "LeRobotRecipe"]

RECIPE = LeRobotRecipe()
