"""Scale-out on existing engines: Ray for collection / evaluation shards, torch DDP for training.

```python
from vlaad_plugin.distributed import RayExecutor
with RayExecutor(address="auto", max_retries=3) as ex:       # or address=None: a local Ray
    collect(PRESETS["quick"], "runs/quick", executor=ex)      # the collect/evaluate executor call
```

`RayExecutor` lives in `vlaad_plugin.executors` (re-exported here, the name the README uses): both
a `concurrent.futures.Executor` and an ``executor(fn, items)`` callable (ordered results), the
interface of `vlaad_plugin.collect` and `vlaad_plugin.closedloop`.
Training under DDP: ``torchrun --nproc_per_node=2 -m vlaad_plugin.distributed.ddp --help``
(see `vlaad_plugin.distributed.ddp`). Ray and torch.distributed import lazily.
"""

from __future__ import annotations

from vlaad_plugin.executors import RayExecutor, add_executor_arguments, executor_from_args

__all__ = [
    "RayExecutor",
    "add_executor_arguments",
    "executor_from_args",
]
