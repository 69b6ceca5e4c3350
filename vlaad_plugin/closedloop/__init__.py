"""Closed-loop evaluation: routes, rollouts, CARLA-style metrics, Wilcoxon tests and reports.

```python
from vlaad_plugin.closedloop import metrics, progress, routes, rollout, stats, tables, report
```

- :mod:`~vlaad_plugin.closedloop.metrics`: route completion RC, infraction penalty IS (CARLA
  Leaderboard 2.1's ``1 / (1 + sum c_j n_j)`` and the older product form ``prod p_j ** n_j``),
  driving score DS = RC x IS, km and collisions per km.
- :mod:`~vlaad_plugin.closedloop.routes`: evaluation routes = (held-out scenario, seed) pairs,
  each with a goal and a time budget from the scenario's geometry.
- :mod:`~vlaad_plugin.closedloop.progress`: the planned route of an episode and the ego's
  progress along it (what RC measures).
- :mod:`~vlaad_plugin.closedloop.rollout`: one closed-loop episode of an agent on a route, and
  routes x seeds in worker processes behind a pluggable executor.
- :mod:`~vlaad_plugin.closedloop.stats`: the route-paired one-sided Wilcoxon signed-rank test
  (exact or normal approximation, said which), the bootstrap interval of ΔDS, the ties.
- :mod:`~vlaad_plugin.closedloop.tables`: the Markdown tables, recomputed from the records.
- :mod:`~vlaad_plugin.closedloop.report`: ``results.md``, ``results.json`` and the plots.
- :mod:`~vlaad_plugin.closedloop.published`: ``vlaad report``, a run's results under
  ``docs/results/`` and the README's tables from them.
- :mod:`~vlaad_plugin.closedloop.seeds`: runs that differ only in their pipeline seed, pooled
  into one comparison over (pipeline seed, route) pairs.

The evaluator knows no policy stack: agents arrive as factories (each recipe in
`vlaad_plugin.recipes` has one). Submodules are imported on first use, so importing this package
is light.
"""

from __future__ import annotations

import importlib

__all__ = [
    "metrics",
    "progress",
    "routes",
    "rollout",
    "stats",
    "tables",
    "report",
    "published",
    "seeds",
]


def __getattr__(name: str):
    if name in __all__:
        return importlib.import_module(f"vlaad_plugin.closedloop.{name}")
    raise AttributeError(f"module 'vlaad_plugin.closedloop' has no attribute {name!r}")
