"""highway-env's multi-agent mode as a PettingZoo `ParallelEnv` with a risk token per agent.

A simulator, not a policy adapter: `vlaad_plugin.adapters.pettingzoo.parallel_env` re-exports it.
Needs the `pettingzoo` extra (imported at the top: this module is only imported when it is used).

    env = parallel_env("highway", n_agents=3, token=RiskToken(scorer, frame_stride=5))
    obs, infos = env.reset(seed=0)     # obs["agent_1"] == {"obs": kinematics, "risk": (1,) float32}

Every controlled vehicle is one agent. Each tick, one frame per vehicle is rendered centred on that
vehicle (`vlaad_plugin.sim.render_frame(env, vehicle=v)`) and all agents are scored in ONE batched
`token.step(frames)` call (stream i = vehicle i), so agent i's risk at step t uses its own frames up to
t. A crashed agent is terminated and leaves `agents` (its vehicle stays on the road, stopped); the
time limit truncates everyone. highway-env computes reward and termination for the first vehicle
only, so per-agent rewards are recomputed here with the scenario's own reward function.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from vlaad_plugin.sim.env import make_env, render_frame

__all__ = ["HighwayParallelEnv", "parallel_env"]

OBS_KEY = "obs"
RISK_KEY = "risk"


class HighwayParallelEnv(ParallelEnv):
    """A `ParallelEnv` over `vlaad_plugin.sim.make_env(..., controlled_vehicles=n_agents)`.

    Args:
        scenario: a `vlaad_plugin.sim` scenario name (highway, merge, roundabout, intersection, ...).
        n_agents: controlled vehicles (>= 1).
        token: a `vlaad_plugin.RiskToken` (its `frame_stride` counts env steps), or None for a
            constant risk of 0 (the "w/o VLAAD" control; no frames are rendered).
        render_mode: None or "rgb_array" (`render()` gives the first agent's frame).
        **make_env_kwargs: forwarded to `make_env` (seed, frame_size, control_hz, duration_s, ...).
    """

    metadata = {
        "name": "vlaad_highway_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str = "highway",
        n_agents: int = 2,
        token: Any = None,
        render_mode: str | None = None,
        **make_env_kwargs: Any,
    ) -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise ValueError(f"n_agents: expected an int >= 1, got {n_agents!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        if token is not None and not (hasattr(token, "step") and hasattr(token, "reset")):
            raise TypeError(
                f"token: expected a RiskToken (with step/reset) or None, got {type(token).__name__}"
            )
        for key in ("controlled_vehicles", "observation", "terminate_on_collision"):
            if key in make_env_kwargs:
                raise ValueError(
                    f"{key} is set by parallel_env; got {key}={make_env_kwargs[key]!r}"
                )
        self.env = make_env(
            scenario,
            controlled_vehicles=n_agents,
            observation="kinematics",
            terminate_on_collision=False,
            **make_env_kwargs,
        )
        self.token = token
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        obs_space, act_space = self.env.observation_space, self.env.action_space
        if n_agents == 1:  # highway-env's single-agent spaces are not tuples
            obs_space, act_space = spaces.Tuple([obs_space]), spaces.Tuple([act_space])
        risk = spaces.Box(0.0, 1.0, (1,), dtype=np.float32)
        self._observation_spaces = {
            a: spaces.Dict({OBS_KEY: obs_space[i], RISK_KEY: risk})
            for i, a in enumerate(self.possible_agents)
        }
        self._action_spaces = {a: act_space[i] for i, a in enumerate(self.possible_agents)}
        self._risk = np.zeros(n_agents, dtype=np.float32)

    # PettingZoo requires the very same space object on every call.
    @functools.cache  # noqa: B019  (one entry per agent name; envs are few)
    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    @property
    def vehicles(self) -> list:
        return list(self.env.unwrapped.controlled_vehicles)

    def _score(self) -> np.ndarray:
        """One batched token call over every vehicle's own frame."""
        if self.token is None:
            return np.zeros(len(self.possible_agents), dtype=np.float32)
        if self.token.num_streams is None or bool(np.any(self.token.needs_frame)):
            frames = np.stack(
                [render_frame(self.env, vehicle=v) for v in self.vehicles]
            )  # (N, S, S, 3)
        else:
            frames = None
        return np.asarray(self.token.step(frames), dtype=np.float32).reshape(-1)

    def _observations(self, raw: Any) -> dict[str, dict[str, np.ndarray]]:
        per_agent = raw if len(self.possible_agents) > 1 else (raw,)
        return {
            a: {
                OBS_KEY: np.asarray(per_agent[i], dtype=self._observation_spaces[a][OBS_KEY].dtype),
                RISK_KEY: self._risk[i : i + 1].copy(),
            }
            for i, a in enumerate(self.possible_agents)
            if a in self.agents
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        raw, info = self.env.reset(seed=seed, options=options)
        if self.token is not None:
            self.token.reset()
        self.agents = list(self.possible_agents)
        self._risk = self._score()
        infos = {a: self._agent_info(i, info) for i, a in enumerate(self.possible_agents)}
        return self._observations(raw), infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() after every agent finished: call reset() first")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(
                f"actions for agents that are not live: {unknown}; live: {self.agents}"
            )
        act = []
        for a in self.possible_agents:
            if a in actions:
                act.append(np.asarray(actions[a], dtype=np.float32))
            else:  # finished (stopped) or idle agents: neutral action
                act.append(np.zeros(self._action_spaces[a].shape, dtype=np.float32))
        raw, _, terminated, truncated, info = self.env.step(tuple(act) if len(act) > 1 else act[0])
        self._risk = self._score()
        live = list(self.agents)
        obs = self._observations(raw)
        rewards, terms, truncs, infos = {}, {}, {}, {}
        for i, a in enumerate(self.possible_agents):
            if a not in live:
                continue
            vehicle = self.vehicles[i]
            rewards[a] = self._agent_reward(i, act[i])
            terms[a] = bool(vehicle.crashed or terminated)
            truncs[a] = bool(truncated)
            infos[a] = self._agent_info(i, info)
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def _agent_reward(self, index: int, action: np.ndarray) -> float:
        u = self.env.unwrapped
        vehicle = self.vehicles[index]
        if hasattr(u, "_agent_reward"):  # intersection: native per-agent rewards
            return float(u._agent_reward(action, vehicle))
        saved = list(u.controlled_vehicles)
        u.controlled_vehicles = [vehicle] + [v for v in saved if v is not vehicle]
        try:
            return float(u._reward(action))
        finally:
            u.controlled_vehicles = saved

    def _agent_info(self, index: int, info: dict) -> dict[str, Any]:
        vehicle = self.vehicles[index]
        infractions = [f for f in info.get("infractions", []) if f.get("agent") == index]
        return {
            "crashed": bool(vehicle.crashed),
            "speed": float(vehicle.speed),
            "risk": float(self._risk[index]),
            "infractions": infractions,
        }

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return render_frame(self.env)

    def close(self) -> None:
        self.env.close()


def parallel_env(
    scenario: str = "highway", n_agents: int = 2, token: Any = None, **kwargs: Any
) -> HighwayParallelEnv:
    """Build a `HighwayParallelEnv` (see there for the arguments)."""
    return HighwayParallelEnv(scenario, n_agents, token, **kwargs)
