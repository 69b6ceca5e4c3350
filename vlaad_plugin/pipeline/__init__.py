"""The pipeline behind `vlaad demo`: the paper's closed-loop comparison, end to end, in highway-env.

```
vlaad demo [--preset smoke|quick|full|token] [--out DIR] [--policy tfpp|sb3|lerobot] [--workers N]
```

The pipeline is a list of stages (`STAGES`) over a recipe (`vlaad_plugin.recipes`): ``--policy
tfpp`` (the TF++-style policy, default), ``sb3`` (a Stable-Baselines3 PPO) or ``lerobot``
(LeRobot's ACT) give the same stages and table; the run directories of the latter default to
``runs/demo-<preset>-sb3`` / ``runs/demo-<preset>-lerobot``.

Stages (each cached in the run directory; a re-run skips the finished ones, ``--redo STAGE``
re-runs one stage and everything after it):

1. ``collect``: the highway-Collide clip dataset (``vlaad_plugin.collect``, the preset's size).
2. ``scorers``: the offline default backbone trained on the training split, then frozen, with a
   VLAAD-MIL head and a clip-level VLAAD head (``vlaad_plugin.training.train_scorer``).
3. ``demos`` (the recipe's): expert demonstrations on the *training* scenario configurations.
4. ``pretrain`` (the recipe's): the policy by behaviour cloning -> the pretrained checkpoint.
5. ``finetune_data`` (the recipe's): the fine-tuning set, shared by the three fine-tuned rows:
   fresh expert demonstrations + DAgger states driven by the pretrained policy, expert-labelled.
6. ``finetune`` (the recipe's): 5 epochs at lr 1e-4 from the pretrained checkpoint — without the
   token, with the VLAAD token, with the VLAAD-MIL token (same data, epochs and lr).
7. ``evaluate``: the four rows on held-out routes (the validation split's scenario
   configurations) x evaluation seeds, closed loop at 20 Hz with a 4 Hz risk token
   (`vlaad_plugin.closedloop.rollout`).
8. ``report``: ``results.md``, ``results.json``, plots (DS per route; risk traces of the MIL and
   non-MIL tokens on an evaluation episode with its collision marked) and a GIF of that episode.

``--preset token`` is the short RiskToken demo (untrained tiny scorer on highway-env, no training).

Modules: `presets` (`PipelinePreset`, `PRESETS`), `rundir` (`RunDir`), `stages` (collect,
scorers, evaluate), `report`, `run` (`run_pipeline`), `token_demo`, `cli` (`vlaad demo`).
"""

from vlaad_plugin.pipeline.cli import add_arguments, run
from vlaad_plugin.pipeline.presets import PRESETS, PipelinePreset
from vlaad_plugin.pipeline.run import run_pipeline
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pipeline.stages import STAGES
from vlaad_plugin.pipeline.token_demo import token_demo
from vlaad_plugin.recipes.base import ROWS

__all__ = [
    "PRESETS",
    "ROWS",
    "STAGES",
    "PipelinePreset",
    "RunDir",
    "add_arguments",
    "run",
    "run_pipeline",
    "token_demo",
]
