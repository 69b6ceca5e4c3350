"""Training, evaluation and plots for VLAAD / VLAAD-MIL scorers.

The entry points are :func:`train_scorer` and :func:`evaluate_run` (also behind ``vlaad train`` /
``vlaad evaluate``); the rooms: `heads` (variants, `TrainConfig`, the head loop),
`backbone_training` (`BackboneTrainConfig`, the offline backbone), `cache` (embeddings),
`outputs` (metrics, table, plots) and `trainer` (one run end to end).
"""

from __future__ import annotations

import importlib

__all__ = [
    "BackboneTrainConfig",
    "ParallelHooks",
    "TrainConfig",
    "evaluate_run",
    "export_variant",
    "train_scorer",
]

_HOMES = {
    "BackboneTrainConfig": "vlaad_plugin.training.backbone_training",
    "TrainConfig": "vlaad_plugin.training.heads",
    "ParallelHooks": "vlaad_plugin.training.trainer",
    "evaluate_run": "vlaad_plugin.training.trainer",
    "export_variant": "vlaad_plugin.training.trainer",
    "train_scorer": "vlaad_plugin.training.trainer",
}


def __getattr__(name: str):
    # Measured import-time cost: the submodules import torch and transformers (~2 s), and
    # `vlaad train --help` / `vlaad_plugin.training.cli` must not pay it; names resolve on use.
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'vlaad_plugin.training' has no attribute {name!r}")
