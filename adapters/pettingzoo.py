"""PettingZoo entry point: `parallel_env(...)`, a highway-env multi-agent `ParallelEnv` with a risk
token per agent.

The environment is a simulator, not a policy adapter: it lives in `vlaad_plugin.sim.multiagent`
(`HighwayParallelEnv`); this module keeps the documented import path working::

    from vlaad_plugin.adapters.pettingzoo import parallel_env
    env = parallel_env("highway", n_agents=3, token=RiskToken(scorer, frame_stride=5))
"""

from __future__ import annotations

from vlaad_plugin.sim.multiagent import HighwayParallelEnv, parallel_env

__all__ = ["HighwayParallelEnv", "parallel_env"]
