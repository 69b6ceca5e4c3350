"""Stable-Baselines3 adapter: a risk observation for gymnasium / VecEnv, and `inject_risk` for models.

The risk token reaches an SB3 policy as one more observation key::

    env = RiskObservationWrapper(env, token)          # obs -> {"obs": obs, "risk": (1,) float32}
    model = inject_risk(PPO.load(...), env=env)       # same algorithm, Dict observation space
    save_pretrained(model, "ckpt")                    # config.json + policy.safetensors, no pickle
    model = from_pretrained("ckpt", env=env)

The adapter verbs (`vlaad_plugin.adapters`): `inject_risk`, `is_risk_injected`, `risk_parameters`,
`save_pretrained`, `from_pretrained`. The package has three rooms:

* `wrappers`: `RiskObservationWrapper`, `FrameInfoWrapper`, `RiskVecEnvWrapper`,
  `make_risk_vec_env`, `carry_vec_normalize` (the env side);
* `surgery`: `inject_risk`, `copy_model`, the `Risk*Policy` classes, `init_discrepancy` (the model
  side; every first feature-reading layer becomes a `vlaad_plugin.adapters.layers.SlicedRiskLinear`,
  so outputs are identical at init for every risk value);
* `persistence`: `save_pretrained` / `from_pretrained` (strict keys, safetensors + JSON).
"""

from vlaad_plugin.adapters.layers import SlicedRiskLinear
from vlaad_plugin.adapters.sb3.persistence import ALGORITHMS, from_pretrained, save_pretrained
from vlaad_plugin.adapters.sb3.surgery import (
    RiskActorCriticPolicy,
    RiskDQNPolicy,
    RiskFeaturesExtractor,
    RiskSACPolicy,
    RiskTD3Policy,
    copy_model,
    init_discrepancy,
    inject_risk,
    is_risk_injected,
    load_original_weights,
    risk_parameters,
)
from vlaad_plugin.adapters.sb3.wrappers import (
    FRAME_KEY,
    OBS_KEY,
    RISK_KEY,
    FrameInfoWrapper,
    RiskObservationWrapper,
    RiskVecEnvWrapper,
    carry_vec_normalize,
    grab_frame,
    make_risk_vec_env,
    risk_observation_space,
)

__all__ = [
    "ALGORITHMS",
    "FRAME_KEY",
    "OBS_KEY",
    "RISK_KEY",
    "FrameInfoWrapper",
    "RiskActorCriticPolicy",
    "RiskDQNPolicy",
    "RiskFeaturesExtractor",
    "RiskObservationWrapper",
    "RiskSACPolicy",
    "RiskTD3Policy",
    "RiskVecEnvWrapper",
    "SlicedRiskLinear",
    "carry_vec_normalize",
    "copy_model",
    "from_pretrained",
    "grab_frame",
    "init_discrepancy",
    "inject_risk",
    "is_risk_injected",
    "load_original_weights",
    "make_risk_vec_env",
    "risk_observation_space",
    "risk_parameters",
    "save_pretrained",
]
