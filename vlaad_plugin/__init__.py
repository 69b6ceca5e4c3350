"""vlaad-plugin: collision-risk tokens for driving agents.

    from vlaad_plugin import RiskToken, VLAADScorer, ScorerConfig, RiskShield

`RiskToken` and `ScorerConfig` import no torch (an ONNX-backed token runs on numpy +
onnxruntime); `VLAADScorer` is imported on first use.
"""

from ._version import __version__
from .config import ScorerConfig
from .shield import RiskShield, ShieldConfig
from .token import RiskToken

__all__ = ["RiskShield", "RiskToken", "ScorerConfig", "ShieldConfig", "VLAADScorer", "__version__"]


def __getattr__(name: str):
    # Module-level lazy import (PEP 562): keeps `import vlaad_plugin` free of torch.
    if name == "VLAADScorer":
        from .scorer import VLAADScorer

        return VLAADScorer
    raise AttributeError(f"module 'vlaad_plugin' has no attribute {name!r}")
