"""Driving policies: the TF++-style policy, its controller/agent, and the privileged expert.

Names are imported lazily so ``import vlaad_plugin.policies`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "TFPPConfig",
    "TFPPStylePolicy",
    "ControllerConfig",
    "WaypointController",
    "TFPPAgent",
    "PrivilegedExpert",
    "DegradedExpert",
]

_LAZY = {
    "TFPPConfig": "vlaad_plugin.policies.tfpp",
    "TFPPStylePolicy": "vlaad_plugin.policies.tfpp",
    "ControllerConfig": "vlaad_plugin.policies.controller",
    "WaypointController": "vlaad_plugin.policies.controller",
    "TFPPAgent": "vlaad_plugin.policies.controller",
    "PrivilegedExpert": "vlaad_plugin.policies.expert",
    "DegradedExpert": "vlaad_plugin.policies.expert",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'vlaad_plugin.policies' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
