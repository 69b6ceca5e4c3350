"""Training, evaluation and plots for VLAAD / VLAAD-MIL scorers.

The entry points are :func:`vlaad_plugin.training.trainer.train_scorer` and
:func:`vlaad_plugin.training.trainer.evaluate_run` (also behind ``vlaad train`` / ``vlaad evaluate``).
Submodules import lazily so ``import vlaad_plugin.training`` stays light.
"""

from __future__ import annotations

__all__ = ["train_scorer", "evaluate_run", "export_variant"]


def __getattr__(name: str):
    if name in __all__:
        from vlaad_plugin.training import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module 'vlaad_plugin.training' has no attribute {name!r}")
