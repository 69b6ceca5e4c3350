"""The TF++ recipe: the TF++-style policy's data, behaviour cloning, fine-tune and agent.

- `dataset`: `DrivingDataset` and the causal risk of its rows;
- `episodes`: demonstrations / DAgger states labelled by the expert's plan (`EpisodeConfig`);
- `demos`: the pipeline's fast hindsight-labelled expert demonstrations and DAgger episodes;
- `training`: behaviour cloning, pre-training and the 5-epoch fine-tune (`BCConfig`);
- `agent`: the closed-loop agent and its factory;
- `recipe`: the pipeline stages (`TFPPRecipe`).
"""

from vlaad_plugin.recipes.tfpp.recipe import TFPPRecipe

__all__ = ["RECIPE", "TFPPRecipe"]

RECIPE = TFPPRecipe()
