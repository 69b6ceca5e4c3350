"""Demonstrations and DAgger states of the TF++-style policy, labelled by the expert's plan.

`collect_demonstrations` (the expert drives) and `collect_policy_states` (a policy drives through
``TFPPAgent``, the expert labels) label every stored state with ``PrivilegedExpert.plan``; the
pipeline's faster hindsight labels for expert episodes are in `vlaad_plugin.recipes.tfpp.demos`.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlaad_plugin.adapters.tfpp import is_risk_injected
from vlaad_plugin.policies import expert as expert_module
from vlaad_plugin.policies.controller import ControllerConfig, TFPPAgent, WaypointController
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.recipes.tfpp.dataset import SOURCE_EXPERT, SOURCE_POLICY, DrivingDataset
from vlaad_plugin.sim.env import make_env, render_frame
from vlaad_plugin.sim.navigation import navigation_command
from vlaad_plugin.strict import StrictConfig, check_int, check_optional_int

__all__ = [
    "EpisodeConfig",
    "collect_demonstrations",
    "collect_policy_states",
    "default_expert",
]


@dataclass(frozen=True)
class EpisodeConfig(StrictConfig):
    """How demonstration / DAgger episodes are driven and recorded.

    Attributes:
        scenario: a ``vlaad_plugin.sim.SCENARIOS`` key.
        variants: scenario variants cycled over episodes.
        episodes: episodes to run.
        seed: episode ``e`` resets with seed ``seed + e``.
        num_waypoints: waypoint labels per row (must equal the policy's ``num_waypoints``).
        waypoint_every: ticks between waypoint labels (5 ticks = 0.25 s at 20 Hz, as TF++).
        store_every: a row is stored every ``store_every`` ticks (the frame stride: 4 Hz frames).
        max_ticks: ticks per episode at most (None: the scenario's duration).
        frame_size: rendered frame side (the policy's ``image_size``).
        control_hz: control ticks per second.
    """

    scenario: str = "highway"
    variants: tuple[int, ...] = (0,)
    episodes: int = 4
    seed: int = 0
    num_waypoints: int = 8
    waypoint_every: int = 5
    store_every: int = DEFAULT_RATES.frame_stride
    max_ticks: int | None = None
    frame_size: int = 128
    control_hz: int = int(DEFAULT_RATES.control_hz)

    def __post_init__(self) -> None:
        if isinstance(self.variants, list):
            object.__setattr__(self, "variants", tuple(self.variants))
        if not self.variants:
            raise ValueError("EpisodeConfig.variants: expected at least one variant, got ()")
        for name in ("episodes", "num_waypoints", "waypoint_every", "store_every", "frame_size"):
            check_int(self, name, minimum=1)
        check_int(self, "control_hz", minimum=1)
        check_optional_int(self, "max_ticks", minimum=1)

    @property
    def horizon_ticks(self) -> int:
        """Ticks covered by the waypoint labels."""
        return self.num_waypoints * self.waypoint_every


def _plan_labels(expert, env, config: EpisodeConfig) -> tuple[np.ndarray, float]:
    """Expert plan -> (W, 2) float32 ego-frame waypoints, target speed (m/s)."""
    if hasattr(expert, "label"):  # PrivilegedExpert: waypoints + target speed from one rollout
        out = expert.label(env, horizon_ticks=config.horizon_ticks, every=config.waypoint_every)
    else:
        out = expert.plan(env, config.horizon_ticks, every=config.waypoint_every)
    if isinstance(out, dict):
        wp, ts = out["waypoints"], out["target_speed"]
    elif hasattr(out, "waypoints"):
        wp, ts = out.waypoints, out.target_speed
    else:
        wp, ts = out
    wp = np.asarray(wp, dtype=np.float32).reshape(-1, 2)
    n = config.num_waypoints
    if len(wp) == 0:
        wp = np.zeros((1, 2), dtype=np.float32)
    if len(wp) < n:  # the rollout ended early (crash / time limit): hold the last position
        wp = np.concatenate([wp, np.repeat(wp[-1:], n - len(wp), axis=0)])
    return wp[:n], float(ts)


def default_expert():
    """The privileged expert of ``vlaad_plugin.policies.expert``."""
    return expert_module.PrivilegedExpert()


_COLUMNS = ("frames", "speed", "command", "waypoints", "target_speed", "episode", "tick")


def _run_episode(config: EpisodeConfig, e: int, expert, agent=None, beta: float = 0.0):
    """One episode: the expert (``agent=None``) or a ``TFPPAgent`` drives; the expert labels.

    Returns ``(columns, crashed)`` with lists per column for the stored ticks.
    """
    cols: dict[str, list] = {k: [] for k in _COLUMNS}
    rng = np.random.default_rng([config.seed, e, 104729])  # DAgger mixing, per episode
    crashed = False
    env = make_env(
        config.scenario,
        variant=config.variants[e % len(config.variants)],
        frame_size=config.frame_size,
        control_hz=config.control_hz,
        simulation_hz=config.control_hz,
    )
    try:
        env.reset(seed=config.seed + e)
        if hasattr(expert, "reset"):
            expert.reset()
        if agent is not None:
            agent.reset()
        command = navigation_command(env)
        limit = config.max_ticks or int(round(env.duration_s * config.control_hz))
        for tick in range(limit):
            store = tick % config.store_every == 0
            # The agent needs a frame every tick; the expert only where a row is stored.
            frame = render_frame(env) if (store or agent is not None) else None
            if store:
                wp, ts = _plan_labels(expert, env, config)
                cols["frames"].append(frame)
                cols["speed"].append(float(env.unwrapped.vehicle.speed))
                cols["command"].append(command)
                cols["waypoints"].append(wp)
                cols["target_speed"].append(ts)
                cols["episode"].append(e)
                cols["tick"].append(tick)
            if agent is None:
                action = expert.act(env)
            else:
                action = agent.act(frame, float(env.unwrapped.vehicle.speed), command)
                if beta > 0 and rng.random() < beta:
                    action = expert.act(env)
            _, _, terminated, truncated, info = env.step(action)
            crashed = crashed or bool(info.get("crashed"))
            if terminated or truncated:
                break
    finally:
        env.close()
    return cols, crashed


def _episode_task(task: dict[str, Any]):
    """Worker entry point (module level so a spawned process can import it)."""
    torch.set_num_threads(1)
    config = EpisodeConfig(**task["config"])
    expert = task["expert"] if task["expert"] is not None else default_expert()
    agent = None
    if task["policy"] is not None:
        policy = TFPPStylePolicy(TFPPConfig.from_dict(task["policy"]["config"]))
        policy.load_state_dict(task["policy"]["state"], strict=True)
        controller = WaypointController(ControllerConfig(**task["controller"]))
        agent = TFPPAgent(policy, controller=controller)
    return _run_episode(config, task["episode"], expert, agent, task["beta"])


def _collect(
    config: EpisodeConfig,
    *,
    expert,
    policy=None,
    token=None,
    controller=None,
    beta: float = 0.0,
    workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> DrivingDataset:
    t_start = time.perf_counter()
    source = SOURCE_EXPERT if policy is None else SOURCE_POLICY
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if workers == 1 or config.episodes == 1:
        agent = None
        if policy is not None:
            agent = TFPPAgent(policy, controller=controller, token=token)
        expert = expert if expert is not None else default_expert()
        results = [_run_episode(config, e, expert, agent, beta) for e in range(config.episodes)]
    else:
        if token is not None or (policy is not None and is_risk_injected(policy)):
            raise ValueError(
                "workers > 1 drives unpatched policies only (a RiskToken cannot be shared across "
                "processes); use workers=1 for a risk-injected policy"
            )
        ship = None
        if policy is not None:
            ship = {
                "config": policy.config.to_dict(),
                "state": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
            }
        ctrl = dataclasses.asdict((controller or WaypointController()).config)
        tasks = [
            {
                "config": config.to_dict(),
                "episode": e,
                "expert": expert,
                "policy": ship,
                "controller": ctrl,
                "beta": beta,
            }
            for e in range(config.episodes)
        ]
        ctx = mp.get_context("spawn")  # no fork of a process holding torch / pygame state
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            results = list(pool.map(_episode_task, tasks))  # episode order kept
    cols: dict[str, list] = {k: [] for k in _COLUMNS}
    for episode_cols, _ in results:
        for k in _COLUMNS:
            cols[k].extend(episode_cols[k])
    crashes = sum(bool(c) for _, c in results)
    n = len(cols["frames"])
    if n == 0:
        raise RuntimeError("collection stored no rows (max_ticks too small?)")
    arrays = {
        k: np.stack(v) if k in ("frames", "waypoints") else np.asarray(v) for k, v in cols.items()
    }
    arrays["source"] = np.full(n, source, dtype=np.int64)
    meta = {
        "collect": config.to_dict(),
        "source": "expert" if source == SOURCE_EXPERT else "policy",
        "crashed_episodes": crashes,
        "beta": beta,
    }
    if log is not None:
        log(
            f"collected {n} rows from {config.episodes} {config.scenario} episodes "
            f"({meta['source']} driving, {crashes} crashed) in {time.perf_counter() - t_start:.1f}s"
            f" with {workers} worker(s)"
        )
    return DrivingDataset(arrays, meta)


def collect_demonstrations(
    config: EpisodeConfig | None = None,
    *,
    expert=None,
    workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> DrivingDataset:
    """Expert demonstrations: the privileged expert drives; every stored state is labelled with the
    expert's own plan (future ego positions in the ego frame + target speed).

    Episodes are independent (episode ``e`` uses seed ``config.seed + e``), so ``workers > 1``
    runs them in spawned worker processes with identical results.
    """
    return _collect(config or EpisodeConfig(), expert=expert, workers=workers, log=log)


def collect_policy_states(
    policy,
    config: EpisodeConfig | None = None,
    *,
    expert=None,
    token=None,
    controller=None,
    beta: float = 0.0,
    workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> DrivingDataset:
    """DAgger-style states: the policy (through ``TFPPAgent``) drives, the expert labels.

    Args:
        policy: the pretrained ``TFPPStylePolicy`` (risk-injected iff ``token`` is given).
        config: episodes / scenario / label settings (use seeds disjoint from evaluation).
        expert: the labelling expert (default: ``PrivilegedExpert()``).
        token: ``RiskToken`` for a risk-injected driving policy (``workers`` must be 1).
        controller: ``WaypointController`` for the agent.
        beta: probability per tick of executing the expert's action instead (DAgger's mixing).
        workers: worker processes (episodes in parallel; same rows as ``workers=1``).
        log: one summary line (None: silent).
    """
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    return _collect(
        config or EpisodeConfig(),
        expert=expert,
        policy=policy,
        token=token,
        controller=controller,
        beta=beta,
        workers=workers,
        log=log,
    )
