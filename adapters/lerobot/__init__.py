"""Inject the VLAAD risk token into LeRobot 0.6.1 policies (ACT, Diffusion), exactly.

::

    policy = inject_risk(ACTPolicy.from_pretrained(path))            # risk = last state element
    pre, post = inject_risk_processors(pre, post, state_dim=n, token=token)
    # or, LeRobot's convention for an extra input: its own feature "observation.risk", shape (1,)
    policy = inject_risk(ACTPolicy.from_pretrained(path), feature="observation.risk")
    pre, post = inject_risk_processors(pre, post, state_dim=n, token=token,
                                       feature="observation.risk")
    save_pretrained(policy, out, preprocessor=pre, postprocessor=post)
    policy = from_pretrained(out)

The adapter verbs (`vlaad_plugin.adapters`): `inject_risk`, `is_risk_injected`, `risk_parameters`,
`save_pretrained`, `from_pretrained`. Three rooms: `surgery` (the policy: every layer that reads the
state becomes a `GatheredRiskLinear`, outputs bitwise identical at init), `processors` (risk stats in
the normalisers, the `RiskTokenProcessorStep`), `persistence` (strict save / load).
"""

from vlaad_plugin.adapters.layers import GatheredRiskLinear
from vlaad_plugin.adapters.lerobot.persistence import (
    RISK_MARKER_FILE,
    from_pretrained,
    load_processors,
    load_state_dict_strict,
    save_pretrained,
    write_dir_atomic,
)
from vlaad_plugin.adapters.lerobot.processors import (
    DEFAULT_RISK_STATS,
    MIN_RISK_STD,
    RiskTokenProcessorStep,
    add_risk_token_step,
    inject_risk_processors,
    risk_stats,
)
from vlaad_plugin.adapters.lerobot.surgery import (
    OBS_RISK,
    OBS_STATE,
    RISK_FEATURES,
    SUPPORTED_POLICIES,
    RiskFeaturePolicyMixin,
    inject_risk,
    is_risk_injected,
    merge_risk_feature,
    risk_info,
    risk_parameters,
)

__all__ = [
    "DEFAULT_RISK_STATS",
    "MIN_RISK_STD",
    "OBS_RISK",
    "OBS_STATE",
    "RISK_FEATURES",
    "RISK_MARKER_FILE",
    "SUPPORTED_POLICIES",
    "GatheredRiskLinear",
    "RiskFeaturePolicyMixin",
    "RiskTokenProcessorStep",
    "add_risk_token_step",
    "from_pretrained",
    "inject_risk",
    "inject_risk_processors",
    "is_risk_injected",
    "load_processors",
    "load_state_dict_strict",
    "merge_risk_feature",
    "risk_info",
    "risk_parameters",
    "risk_stats",
    "save_pretrained",
    "write_dir_atomic",
]
