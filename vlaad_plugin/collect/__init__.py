"""highway-Collide collection: failing agents, clip cutting, x5 augmentation, captions, splits.

```python
from vlaad_plugin.collect import PRESETS, collect, collect_shard, make_shards
summary = collect(PRESETS["quick"], "runs/quick", workers=2)     # manifest.jsonl + DATASET.md
records = collect_shard(PRESETS["smoke"], make_shards(PRESETS["smoke"])[0], "runs/x")  # one shard
```

Shards (one episode: split, scenario, variant, role, seed) are independent and deterministic;
`collect` takes any ``executor(fn, items)`` that returns results in order (`vlaad_plugin.executors`:
a process pool or Ray tasks); `run_shards` is the retrying, manifest-writing shard loop over a
`concurrent.futures.Executor` such as `RayExecutor`. The failing agent is pluggable through
``CollectConfig.failing_agent = "module:factory"``.

`collect_stock` (`vlaad collect-stock`) collects highway-env's own registered envs instead of the
project's worlds, filmed by their own viewer, in the same manifest format:

```python
from vlaad_plugin.collect import StockCollectConfig, collect_stock
collect_stock(StockCollectConfig(env_ids=("roundabout-v0",), train_seeds=(3000, 96)), "runs/stock")
```
"""

from vlaad_plugin.collect.captions import (
    PARAPHRASE_PROMPT,
    SUMMARISE_PROMPT,
    Captioner,
    OllamaClient,
    collision_caption,
    frame_facts,
    normal_caption,
)
from vlaad_plugin.collect.card import card_table, write_card
from vlaad_plugin.collect.clips import (
    Cut,
    collision_cuts,
    feasible_range,
    normal_windows,
    position_range,
)
from vlaad_plugin.collect.config import PRESETS, CollectConfig, preset
from vlaad_plugin.collect.runner import CollectSummary, collect, run_shards
from vlaad_plugin.collect.shards import (
    Shard,
    ShardResult,
    collect_shard,
    make_agent,
    make_shards,
    run_shard,
)
from vlaad_plugin.collect.stock_envs import StockCollectConfig, collect_stock, stock_episode

__all__ = [
    "PRESETS",
    "CollectConfig",
    "preset",
    "collect",
    "CollectSummary",
    "run_shards",
    "Shard",
    "ShardResult",
    "make_shards",
    "collect_shard",
    "run_shard",
    "make_agent",
    "Cut",
    "collision_cuts",
    "feasible_range",
    "normal_windows",
    "position_range",
    "Captioner",
    "OllamaClient",
    "SUMMARISE_PROMPT",
    "PARAPHRASE_PROMPT",
    "collision_caption",
    "normal_caption",
    "frame_facts",
    "card_table",
    "write_card",
    "StockCollectConfig",
    "collect_stock",
    "stock_episode",
]
