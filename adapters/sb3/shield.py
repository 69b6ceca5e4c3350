"""The risk shield for Stable-Baselines3: a policy wrapper (``predict``) and a VecEnv wrapper.

Both keep one `vlaad_plugin.shield.RiskShield` per env and override an env's action with the
safe one while its shield is engaged (`vlaad_plugin.adapters.shield` explains the shield):

- **discrete** action spaces (highway-env's ``DiscreteMetaAction``): the ``SLOWER`` meta-action
  (`slower_index`: read from the env's action type, else highway-env's default numbering);
- **continuous** (``Box``): full braking, the first action dimension (acceleration) at its lower
  bound, the rest (steering) kept. In highway-env a full brake held on a stopped car drives it
  backwards (its speed may go negative). `ShieldVecEnv(..., standstill=True)` reads each engaged
  env's ego speed (``venv.get_attr("unwrapped")``) and brakes to a standstill instead
  (`vlaad_plugin.adapters.shield.stop_acceleration`, as the closed-loop
  `vlaad_plugin.adapters.shield.ShieldedAgent` does); `ShieldedPolicy` sees observations only and
  keeps the full brake: prefer the VecEnv wrapper, or the discrete ``SLOWER``, where long
  engagements are expected.

The risk is the observation's ``"risk"`` key (`RiskObservationWrapper` / `RiskVecEnvWrapper`), or
``risk_fn(observation) -> (n_envs,)`` for any other source (e.g. the oracle). Below the threshold
the policy's actions pass through bitwise unchanged::

    venv = ShieldVecEnv(make_risk_vec_env(fns, token), ShieldConfig(threshold=0.4))
    model.learn(...) / evaluate_policy(model, venv)         # venv.interventions, venv.episode_log
    policy = ShieldedPolicy(model, ShieldConfig(threshold=0.4), slower=slower_index(env))
    action, state = policy.predict(obs, deterministic=True)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from vlaad_plugin.adapters.sb3.wrappers import RISK_KEY
from vlaad_plugin.adapters.shield import make_shield, stop_acceleration
from vlaad_plugin.shield import RiskShield, ShieldConfig

__all__ = [
    "HIGHWAY_SLOWER",
    "SHIELD_INFO_KEY",
    "ShieldVecEnv",
    "ShieldedPolicy",
    "observation_risk",
    "safe_actions",
    "slower_index",
]

HIGHWAY_SLOWER = {5: 4, 3: 0}
"""highway-env's ``SLOWER`` index by the size of its meta-action set (all actions; longitudinal
only), used when the env's action type cannot be asked."""
SHIELD_INFO_KEY = "vlaad_shield"
"""The info key `ShieldVecEnv` sets per step: whether that env's action was overridden."""


def slower_index(env: Any = None, n_actions: int | None = None) -> int:
    """The ``SLOWER`` meta-action's index: from ``env``'s highway-env action type, else from the
    size of the discrete action space (highway-env's default numbering)."""
    if env is not None:
        action_type = getattr(getattr(env, "unwrapped", env), "action_type", None)
        indexes = getattr(action_type, "actions_indexes", None)
        if indexes and "SLOWER" in indexes:
            return int(indexes["SLOWER"])
        n_actions = n_actions or getattr(getattr(env, "action_space", None), "n", None)
    if n_actions is not None and int(n_actions) in HIGHWAY_SLOWER:
        return HIGHWAY_SLOWER[int(n_actions)]
    raise ValueError(
        f"cannot tell the SLOWER meta-action of a {n_actions}-action space; pass slower=<index> "
        "(highway-env: env.unwrapped.action_type.actions_indexes['SLOWER'])"
    )


def safe_actions(
    space: spaces.Space, actions: np.ndarray, engaged: np.ndarray, slower: int | None = None
) -> np.ndarray:
    """``actions`` (n, ...) with the engaged rows replaced by the space's safe action (a copy)."""
    out = np.array(actions, copy=True)
    if not engaged.any():
        return out
    if isinstance(space, spaces.Discrete):
        out[engaged] = slower if slower is not None else slower_index(n_actions=int(space.n))
    elif isinstance(space, spaces.Box):
        out[engaged, ..., 0] = np.asarray(space.low, dtype=out.dtype).reshape(-1)[0]
    else:
        raise TypeError(
            f"the shield supports Discrete and Box action spaces, got {type(space).__name__}"
        )
    return out


def observation_risk(observation: Any) -> np.ndarray:
    """The ``"risk"`` key of a Dict observation as ``(n,)`` float."""
    if not isinstance(observation, dict) or RISK_KEY not in observation:
        raise KeyError(
            f"expected a Dict observation with a {RISK_KEY!r} key (RiskObservationWrapper / "
            "RiskVecEnvWrapper), or pass risk_fn=observation -> (n_envs,) risks"
        )
    return np.asarray(observation[RISK_KEY], dtype=np.float64).reshape(-1)


class _Shields:
    """One `RiskShield` per env, with per-env episode logs of interventions."""

    def __init__(self, config: ShieldConfig | None) -> None:
        self.config = config or ShieldConfig()
        self.shields: list[RiskShield] = []

    def resize(self, n: int) -> None:
        if len(self.shields) != n:
            self.shields = [make_shield(self.config) for _ in range(n)]

    def update(self, risks: np.ndarray) -> np.ndarray:
        self.resize(len(risks))
        return np.array([s.update(r) for s, r in zip(self.shields, risks, strict=True)], bool)

    def reset(self, index: int) -> None:
        self.shields[index].reset()

    @property
    def interventions(self) -> int:
        return sum(s.interventions for s in self.shields)

    @property
    def ticks(self) -> int:
        return sum(s.ticks for s in self.shields)


class ShieldedPolicy:
    """An SB3 model or policy whose ``predict`` is overridden by the safe action while its shield
    (one per env of the observation batch) is engaged.

    Args:
        model: anything with SB3's ``predict(observation, state, episode_start, deterministic)``.
        config: the shield's `ShieldConfig`.
        risk_fn: ``observation -> (n,)`` risks (default: the observation's ``"risk"`` key).
        slower: the ``SLOWER`` index for a discrete action space (default: `slower_index` of the
            space's size).

    ``episode_start`` (as SB3 passes it) resets that env's shield; call `reset` between episodes
    otherwise.
    """

    def __init__(
        self,
        model: Any,
        config: ShieldConfig | None = None,
        *,
        risk_fn: Callable[[Any], Any] | None = None,
        slower: int | None = None,
    ) -> None:
        self.model = model
        self.action_space = model.action_space
        self.risk_fn = risk_fn or observation_risk
        self.slower = slower
        self._shields = _Shields(config)
        self.engaged = np.zeros(0, bool)

    @property
    def shields(self) -> list[RiskShield]:
        return self._shields.shields

    @property
    def interventions(self) -> int:
        """Ticks overridden, over all envs, since construction."""
        return self._shields.interventions

    def reset(self) -> None:
        for i in range(len(self.shields)):
            self._shields.reset(i)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        actions, state = self.model.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )
        risks = np.asarray(self.risk_fn(observation), dtype=np.float64).reshape(-1)
        shape = self.action_space.shape
        batch = np.asarray(actions).reshape((-1, *shape))  # (n, ...)
        if len(batch) != len(risks):
            raise ValueError(f"{len(batch)} actions but {len(risks)} risks in the observation")
        self._shields.resize(len(risks))
        if episode_start is not None:
            for i in np.flatnonzero(np.asarray(episode_start, bool).reshape(-1)):
                self._shields.reset(int(i))
        self.engaged = self._shields.update(risks)
        if not self.engaged.any():
            return actions, state
        safe = safe_actions(self.action_space, batch, self.engaged, self.slower)
        return safe.reshape(np.shape(actions)), state


class ShieldVecEnv(VecEnvWrapper):
    """A VecEnv whose actions are overridden by the safe one where that env's shield is engaged.

    The shield of env ``i`` reads the risk of the observation the actions were chosen on (the
    last one this wrapper returned: causal) and is reset when env ``i``'s episode ends. Each
    step's infos get ``info["vlaad_shield"]`` (whether env ``i``'s action was overridden).

    Args:
        venv: a VecEnv whose observations carry the risk (`RiskVecEnvWrapper`), or any VecEnv
            with ``risk_fn``.
        config: the shield's `ShieldConfig`.
        risk_fn: ``observation -> (n_envs,)`` risks (default: the ``"risk"`` key).
        slower: ``SLOWER``'s index for a discrete action space (default: asked of the first env).
        standstill: continuous highway-env actions only: brake each engaged env to a standstill
            and hold it there (`stop_acceleration` of its ego's speed) instead of full braking,
            which reverses a stopped car. Cheap on a ``DummyVecEnv``; a ``SubprocVecEnv`` sends
            each engaged env back per step (``get_attr``).

    Attributes:
        episode_log: per finished episode, ``{"env", "ticks", "interventions"}``.
    """

    def __init__(
        self,
        venv: VecEnv,
        config: ShieldConfig | None = None,
        *,
        risk_fn: Callable[[Any], Any] | None = None,
        slower: int | None = None,
        standstill: bool = False,
    ) -> None:
        super().__init__(venv)
        if standstill:
            space = self.action_space
            if not isinstance(space, spaces.Box) or not (
                float(np.ravel(space.low)[0]) == -1.0 and float(np.ravel(space.high)[0]) == 1.0
            ):
                raise ValueError(
                    "standstill=True brakes highway-env's ContinuousAction (acceleration in "
                    f"[-1, 1] first); got the action space {space}"
                )
        self.standstill = bool(standstill)
        self.risk_fn = risk_fn or observation_risk
        if slower is None and isinstance(self.action_space, spaces.Discrete):
            try:
                env = venv.get_attr("unwrapped", [0])[0]
            except (AttributeError, IndexError, TypeError):
                env = None
            slower = slower_index(env, n_actions=int(self.action_space.n))
        self.slower = slower
        self._shields = _Shields(config)
        self._shields.resize(self.num_envs)
        self._risk = np.zeros(self.num_envs)
        self._engaged = np.zeros(self.num_envs, bool)
        self._episode = np.zeros((self.num_envs, 2), np.int64)  # (ticks, interventions)
        self.episode_log: list[dict[str, int]] = []

    @property
    def shields(self) -> list[RiskShield]:
        return self._shields.shields

    @property
    def interventions(self) -> int:
        return self._shields.interventions

    @property
    def intervention_rate(self) -> float:
        ticks = self._shields.ticks
        return self._shields.interventions / ticks if ticks else 0.0

    def _observe(self, obs: Any) -> None:
        risk = np.asarray(self.risk_fn(obs), dtype=np.float64).reshape(-1)
        if risk.shape != (self.num_envs,):
            raise ValueError(f"expected {self.num_envs} risks per step, got shape {risk.shape}")
        self._risk = risk

    def reset(self) -> Any:
        obs = self.venv.reset()
        for i in range(self.num_envs):
            self._shields.reset(i)
        self._episode[:] = 0
        self._observe(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._engaged = self._shields.update(self._risk)
        self._episode[:, 0] += 1
        self._episode[:, 1] += self._engaged
        batch = np.asarray(actions).reshape((self.num_envs, *self.action_space.shape))
        if self._engaged.any():
            safe = safe_actions(self.action_space, batch, self._engaged, self.slower)
            if self.standstill:
                engaged = np.flatnonzero(self._engaged)
                envs = self.venv.get_attr("unwrapped", engaged.tolist())
                for i, env in zip(engaged, envs, strict=True):
                    safe[i, ..., 0] = stop_acceleration(env)
            actions = safe.reshape(np.shape(actions))
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            info[SHIELD_INFO_KEY] = bool(self._engaged[i])
        for i in np.flatnonzero(dones):
            ticks, interventions = (int(x) for x in self._episode[i])
            self.episode_log.append({"env": int(i), "ticks": ticks, "interventions": interventions})
            self._episode[i] = 0
            self._shields.reset(int(i))
        self._observe(obs)
        return obs, rewards, dones, infos
