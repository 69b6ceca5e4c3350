"""Closed-loop episodes of an agent on a route, and routes x seeds across worker processes.

An **agent** is any object with ``reset()`` and ``act(env, frame) -> action`` (``(2,)`` float32
``[acceleration, steering]`` in [-1, 1]); ``frame`` is the tick's rendered ``(S, S, 3)`` uint8
frame (``vlaad_plugin.sim.render_frame``). A plain callable ``agent(env, frame)`` works too. If
the agent has a ``token`` attribute (a ``RiskToken``), the rollout wraps it to time it apart from
the policy and to record its risk trace.

Agents cross process boundaries as **factories**: small picklable, hashable objects whose
``build()`` returns the agent (`CheckpointAgentFactory` subclasses load a policy checkpoint and,
for the token rows, a scorer checkpoint — safetensors + JSON only; each recipe in
`vlaad_plugin.recipes` has one). This module knows no policy stack. Each worker builds an agent once per
factory and reuses it for all its episodes.

**Executors** are pluggable and are the collection's (`vlaad_plugin.executors`): any
callable ``executor(fn, items) -> iterator of fn(item) in the order of items`` —
``SerialExecutor``, ``LocalExecutor(workers)`` (spawned worker processes, the default when
``workers > 1``), or a Ray executor with the same call. ``fn`` is the module-level `run_task`, and
items are picklable `EpisodeTask`s.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env.vehicle.kinematics import Vehicle
from tqdm.auto import tqdm

from vlaad_plugin.closedloop.metrics import episode_record
from vlaad_plugin.closedloop.progress import RouteProgress, plan_route
from vlaad_plugin.closedloop.routes import Route, episode_seed
from vlaad_plugin.closedloop.timed_token import TimedToken
from vlaad_plugin.executors import LocalExecutor
from vlaad_plugin.policies.expert import PrivilegedExpert
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.sim.env import make_env, render_frame
from vlaad_plugin.strict import StrictConfig, check_bool, check_float, check_int
from vlaad_plugin.token import RiskToken

__all__ = [
    "RolloutConfig",
    "EpisodeTask",
    "run_episode",
    "run_task",
    "cached_agent",
    "evaluate",
    "CheckpointAgentFactory",
    "CollectionDriver",
    "ConstantAgentFactory",
    "ExpertAgentFactory",
    "WarmupAgentFactory",
]

_INFRACTION_KEYS = (
    "type",
    "tick",
    "time_s",
    "message",
    "other_class",
    "other_id",
    "ego_speed",
    "other_speed",
    "secondary",
    "inferred",
)


@dataclass(frozen=True)
class RolloutConfig(StrictConfig):
    """How closed-loop episodes are driven and what they record.

    Attributes:
        control_hz: control ticks per second (the agent acts every tick; 20 as TF++,
            `vlaad_plugin.rates.DEFAULT_RATES`).
        frame_size: rendered frame side in pixels (the policy's and the scorer's input).
        stuck_speed_mps: below this speed the ego counts as standing still.
        stuck_seconds: standing still this long ends the route with a ``stuck`` infraction
            (CARLA's "agent blocked").
        off_route_seconds: this long off the planned route (another exit, off the road) ends
            the route, without an infraction of its own: RC charges it (CARLA's route
            deviation).
        frame_stride: ticks between recorded frames (the token's stride: 4 Hz at 20 Hz ticks).
        record_risk: store the token's per-tick risk in the record (``risk`` list).
        record_frames: store the 4 Hz frames in the record (``frames`` array; for plots / GIFs,
            not written to results.json).
    """

    control_hz: int = int(DEFAULT_RATES.control_hz)
    frame_size: int = 128
    stuck_speed_mps: float = 0.5
    stuck_seconds: float = 6.0
    off_route_seconds: float = 3.0
    frame_stride: int = DEFAULT_RATES.frame_stride
    record_risk: bool = True
    record_frames: bool = False

    def __post_init__(self) -> None:
        check_int(self, "control_hz", minimum=1, maximum=200)
        check_int(self, "frame_size", minimum=16, maximum=1024)
        check_int(self, "frame_stride", minimum=1, maximum=200)
        check_float(self, "stuck_speed_mps", minimum=0.0, inclusive=False)
        check_float(self, "stuck_seconds", minimum=0.0, inclusive=False)
        check_float(self, "off_route_seconds", minimum=0.0, inclusive=False)
        check_bool(self, "record_risk")
        check_bool(self, "record_frames")


def _compact(inf: Mapping[str, Any]) -> dict[str, Any]:
    return {k: inf[k] for k in _INFRACTION_KEYS if k in inf}


def _unlogged_crash(env, tick: int, dt: float) -> dict[str, Any]:
    """An infraction for a crash the env flagged without logging a contact.

    highway-env can crash a vehicle through its ``impact`` (a collision predicted one sub-step
    ahead, applied in ``Vehicle.step``) without ``handle_collisions`` seeing the overlap, so the
    sim's contact log misses it. The partner is taken to be the nearest other actor.
    """
    u = env.unwrapped
    ego = u.vehicle
    others = [o for o in list(u.road.vehicles) + list(u.road.objects) if o is not ego]
    kind, other_class = "vehicle", None
    if others:
        nearest = min(others, key=lambda o: float(np.linalg.norm(o.position - ego.position)))
        other_class = type(nearest).__name__
        if type(nearest).__name__ == "Pedestrian":
            kind = "pedestrian"
        elif not isinstance(nearest, Vehicle):
            kind = "layout"
    return {
        "type": kind,
        "tick": tick,
        "time_s": round(tick * dt, 4),
        "message": f"Agent crashed (contact not logged by the sim; nearest actor {other_class})",
        "other_class": other_class,
        "ego_speed": round(float(ego.speed), 3),
        "inferred": True,
    }


def _tick_infractions(env, info: Mapping[str, Any], ticks: int, dt: float) -> list[dict]:
    """This tick's infractions: one per (type, partner), since the sim can log one contact twice;
    a crash the sim flagged without a contact becomes an inferred one (`_unlogged_crash`)."""
    new, seen = [], set()
    for inf in info.get("infractions", []):
        key = (inf.get("type"), inf.get("other_id"))
        if key not in seen:
            seen.add(key)
            new.append(_compact(inf))
    if not new and info.get("crashed"):
        new = [_unlogged_crash(env, ticks, dt)]
    return new


def _timing_ms(ticks: int, t_act: float, t_token: float, t_sim: float, t_render: float):
    """Per-tick milliseconds of the policy (without the token), token, sim step and render."""
    n = max(ticks, 1)
    return {
        "policy": 1e3 * (t_act - t_token) / n,
        "token": 1e3 * t_token / n,
        "sim": 1e3 * t_sim / n,
        "render": 1e3 * t_render / n,
    }


def _route_env(route: Route, config: RolloutConfig):
    """The route's env: frames only, control and physics at the rollout's rate."""
    return make_env(
        route.scenario,
        variant=route.variant,
        frame_size=config.frame_size,
        control_hz=config.control_hz,
        simulation_hz=config.control_hz,
        observation="none",
        duration_s=route.duration_s + 1.0,  # the route's own budget ends it first
    )


def _timed_token(agent: Any) -> TimedToken | None:
    """Wrap the agent's token (if any) in a cleared `TimedToken`; the rollout puts it back."""
    token = getattr(agent, "token", None)
    if token is None:
        return None
    timed = token if isinstance(token, TimedToken) else TimedToken(token)
    agent.token = timed
    timed.clear()
    return timed


def _stuck(ticks: int, dt: float, seconds: float) -> dict[str, Any]:
    """The ``stuck`` infraction (CARLA's "agent blocked"): it ends the route."""
    return {
        "type": "stuck",
        "tick": ticks,
        "time_s": round(ticks * dt, 4),
        "message": f"Agent stood still for {seconds:g} s",
    }


def _route_end(progress: RouteProgress, terminated: bool, off_route_ticks: int) -> str | None:
    """How the route ends after this tick (None: it goes on), collisions aside."""
    if progress.completed:
        return "completed"
    # The env ends an episode itself at any exit or the end of the road: short of the goal, the
    # ego left the planned route (e.g. another intersection exit).
    if terminated or progress.off_route_ticks >= off_route_ticks:
        return "off_route"
    return None


@dataclass
class _Drive:
    """What the tick loop of one episode accumulates."""

    infractions: list[dict[str, Any]] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    distance: float = 0.0
    ticks: int = 0
    outcome: str = "timeout"
    t_act: float = 0.0
    t_sim: float = 0.0
    t_render: float = 0.0


def _drive(env, act, route: Route, config: RolloutConfig, progress: RouteProgress) -> _Drive:
    """Tick the episode ``env`` was reset to until the route ends (see `run_episode`)."""
    d = _Drive()
    dt = 1.0 / config.control_hz
    stuck_ticks = int(math.ceil(config.stuck_seconds * config.control_hz))
    off_route_ticks = int(math.ceil(config.off_route_seconds * config.control_hz))
    still = 0
    last_pos = np.array(env.unwrapped.vehicle.position, dtype=np.float64)
    progress.update(last_pos)
    for tick in range(int(round(route.duration_s * config.control_hz))):
        t0 = time.perf_counter()
        frame = render_frame(env)
        t1 = time.perf_counter()
        if config.record_frames and tick % config.frame_stride == 0:
            d.frames.append(frame)
        action = act(env, frame)
        t2 = time.perf_counter()
        _, _, terminated, truncated, info = env.step(action)
        t3 = time.perf_counter()
        d.t_render, d.t_act, d.t_sim = d.t_render + t1 - t0, d.t_act + t2 - t1, d.t_sim + t3 - t2
        d.ticks += 1
        ego = env.unwrapped.vehicle
        pos = np.array(ego.position, dtype=np.float64)
        d.distance += float(np.linalg.norm(pos - last_pos))
        last_pos = pos
        progress.update(pos)
        new = _tick_infractions(env, info, d.ticks, dt)
        d.infractions.extend(new)
        if new or info.get("crashed"):
            d.outcome = "collision"
            break
        end = _route_end(progress, terminated, off_route_ticks)
        if end is not None:
            d.outcome = end
            break
        still = still + 1 if float(ego.speed) < config.stuck_speed_mps else 0
        if still >= stuck_ticks:
            d.outcome = "stuck"
            d.infractions.append(_stuck(d.ticks, dt, config.stuck_seconds))
            break
        if truncated:
            break
    return d


def run_episode(
    agent: Any,
    route: Route,
    eval_seed: int = 0,
    config: RolloutConfig | None = None,
) -> dict[str, Any]:
    """Drive one closed-loop episode of ``agent`` on ``route``.

    The route is planned from the ego's start to ``route.goal`` (`progress.plan_route`) and the
    ego's progress along the plan is measured every tick. The episode ends when the goal is
    reached, on a collision (the env terminates), when the ego is stuck (``stuck_seconds`` below
    ``stuck_speed_mps``), when it has left the planned route (``off_route_seconds`` off it, or
    the env ended the episode at another exit), or when the time budget runs out.

    Returns:
        A results.json record (`metrics.episode_record`) with ``outcome`` (completed | collision |
        stuck | off_route | timeout), ``progress_m`` and ``route_length_m`` (the plan's),
        ``route_plan``, ``ticks``, ``sim_seconds``, ``timing_ms`` (per-tick means of policy,
        token, sim step, render), ``token_stats`` (the token's counters over this episode),
        optionally ``risk`` (per tick) and ``frames``
        ((F, S, S, 3) uint8 at ``frame_stride``).
    """
    config = config or RolloutConfig()
    seed = episode_seed(route.seed, eval_seed)
    env = _route_env(route, config)
    timed = _timed_token(agent)
    try:
        env.reset(seed=seed)
        if hasattr(agent, "reset"):
            agent.reset()
        if timed is not None:
            timed.start_episode()
        progress = RouteProgress(plan_route(env, route.goal), env.unwrapped.road.network)
        d = _drive(env, agent.act if hasattr(agent, "act") else agent, route, config, progress)
    finally:
        env.close()
        if timed is not None:
            agent.token = timed.inner
    t_token = timed.seconds if timed is not None else 0.0
    extra: dict[str, Any] = {
        "scenario": route.config_name,
        "episode_seed": seed,
        "outcome": d.outcome,
        "route_plan": progress.plan.to_dict(),
        "ticks": d.ticks,
        "sim_seconds": round(d.ticks / config.control_hz, 4),
        "timing_ms": _timing_ms(d.ticks, d.t_act, t_token, d.t_sim, d.t_render),
    }
    if timed is not None:
        extra["token_stats"] = timed.episode_stats()
        if config.record_risk:
            extra["risk"] = [round(r, 5) for r in timed.trace]
    if config.record_frames:
        extra["frames"] = np.stack(d.frames) if d.frames else np.zeros((0, 1, 1, 3), np.uint8)
    return episode_record(
        route=route.name,
        seed=eval_seed,
        distance_m=d.distance,
        route_length_m=progress.plan.length_m,
        progress_m=progress.best_m,
        infractions=d.infractions,
        completed=d.outcome == "completed",
        **extra,
    )


# ---- agents -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CheckpointAgentFactory:
    """Base of the factories that build an agent from checkpoint directories (safetensors + JSON).

    Attributes:
        policy_dir: the policy checkpoint (risk-injected for token rows).
        scorer_dir: ``VLAADScorer`` directory for the risk token (None: no token).
        frame_stride: ticks per token frame (`DEFAULT_RATES`: 4 Hz frames at 20 Hz ticks).
    """

    policy_dir: str
    scorer_dir: str | None = None
    frame_stride: int = DEFAULT_RATES.frame_stride

    def token(self) -> Any:
        """A fresh ``RiskToken`` over ``scorer_dir``, or None for a row without the token."""
        if self.scorer_dir is None:
            return None
        return RiskToken.from_pretrained(self.scorer_dir, frame_stride=self.frame_stride)

    def build(self) -> Any:
        raise NotImplementedError(f"{type(self).__name__} must implement build()")


class _ConstantAgent:
    def __init__(self, action: tuple[float, float]) -> None:
        self.action = np.asarray(action, dtype=np.float32)

    def reset(self) -> None:
        pass

    def act(self, env, frame) -> np.ndarray:
        return self.action.copy()


@dataclass(frozen=True)
class ConstantAgentFactory:
    """An agent that always sends one action (default: keep speed, wheels straight): a floor
    baseline and a cheap agent for tests."""

    action: tuple[float, float] = (0.0, 0.0)

    def build(self) -> Any:
        return _ConstantAgent(self.action)


class _ExpertAgent:
    def __init__(self) -> None:
        self.expert = PrivilegedExpert()

    def reset(self) -> None:
        self.expert.reset()

    def act(self, env, frame) -> np.ndarray:
        return self.expert.act(env)


@dataclass(frozen=True)
class ExpertAgentFactory:
    """The privileged expert (reads the simulator state): the upper reference of a table."""

    def build(self) -> Any:
        return _ExpertAgent()


class _WarmupAgent:
    def __init__(self, agent: Any, ticks: int) -> None:
        self.agent, self.ticks = agent, ticks
        self.expert = PrivilegedExpert()
        self._tick = 0

    def reset(self) -> None:
        self._tick = 0
        self.expert.reset()
        if hasattr(self.agent, "reset"):
            self.agent.reset()

    def act(self, env, frame) -> Any:
        act = self.agent.act if hasattr(self.agent, "act") else self.agent
        own = act(env, frame)  # fed every tick: its history and any token stay current
        self._tick += 1
        return self.expert.act(env) if self._tick <= self.ticks else own


@dataclass(frozen=True)
class WarmupAgentFactory:
    """The privileged expert drives the first ``ticks`` ticks of each episode, then ``agent``
    does. The agent sees every tick from the start (its action is dropped during the warm-up),
    so a token or a policy history has frames before the hand-over. ``ticks=0``: the agent alone.
    """

    agent: Any
    ticks: int

    def __post_init__(self) -> None:
        if isinstance(self.ticks, bool) or not isinstance(self.ticks, int):
            raise TypeError(f"WarmupAgentFactory.ticks: expected an int, got {self.ticks!r}")
        if self.ticks < 0:
            raise ValueError(f"WarmupAgentFactory.ticks: expected an int >= 0, got {self.ticks}")

    @property
    def policy_dir(self) -> str | None:
        """The wrapped agent's checkpoint (`cached_agent` rebuilds on change)."""
        return getattr(self.agent, "policy_dir", None)

    def build(self) -> Any:
        return _WarmupAgent(self.agent.build(), self.ticks)


class CollectionDriver:
    """A closed-loop agent (``act(env, frame)``) as `vlaad collect`'s failing agent
    (``agent(env) -> action``): each tick it renders its frame (`render_frame`) as the rollout
    does, so the collection films the crashes this agent has in closed loop.

    Args:
        agent: a built agent (``reset()``, ``act(env, frame)``).
        frame_size: the frame side the agent reads; control_hz: the tick rate it was trained at.
            The collection's env must match both (`make_env`'s ``frame_size`` and
            ``control_hz``), else the first call raises ``ValueError``.
    """

    def __init__(self, agent: Any, *, frame_size: int, control_hz: float) -> None:
        self.agent, self.frame_size, self.control_hz = agent, int(frame_size), float(control_hz)

    def reset(self) -> None:
        self.agent.reset()

    def __call__(self, env) -> np.ndarray:
        got = (int(env.frame_size), float(env.control_hz))
        if got != (self.frame_size, self.control_hz):
            raise ValueError(
                f"CollectionDriver: the agent reads {self.frame_size} px frames at "
                f"{self.control_hz:g} Hz, the env gives {got[0]} px at {got[1]:g} Hz (collect "
                f"with --frame-size {self.frame_size} --set control_hz={self.control_hz:g} "
                f"--set simulation_hz={self.control_hz:g})"
            )
        return self.agent.act(env, render_frame(env))


# ---- tasks and executors ----------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeTask:
    """One (row, route, evaluation seed) episode to run in any process."""

    row: str
    factory: Any
    route: Route
    eval_seed: int
    config: RolloutConfig = field(default_factory=RolloutConfig)


_AGENTS: dict[Any, Any] = {}


def cached_agent(factory: Any, cache: dict[Any, Any] | None = None) -> Any:
    """``factory.build()``, built once per process and reused. A factory with a ``policy_dir`` is
    rebuilt when that directory has been replaced since (checkpoints are written atomically as a
    new directory), so a long-lived process never drives a stale checkpoint."""
    cache = _AGENTS if cache is None else cache
    key: tuple[Any, ...] = (factory,)
    policy_dir = getattr(factory, "policy_dir", None)
    if policy_dir is not None:
        try:
            st = os.stat(policy_dir)
            key = (factory, st.st_ino, st.st_mtime_ns)
        except OSError:
            pass  # build() reports the missing checkpoint
    agent = cache.get(key)
    if agent is None:
        for old in [k for k in cache if k[0] == factory]:
            del cache[old]
        agent = cache[key] = factory.build()
    return agent


def run_task(task: EpisodeTask) -> tuple[str, dict[str, Any]]:
    """Run one task (agents are built once per factory per process, `cached_agent`). Returns
    ``(row, record)``."""
    agent = cached_agent(task.factory)
    record = run_episode(agent, task.route, task.eval_seed, task.config)
    return task.row, record


def evaluate(
    agents: Mapping[str, Any],
    routes: Sequence[Route],
    seeds: Sequence[int],
    config: RolloutConfig | None = None,
    *,
    executor: Any = None,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, list[dict[str, Any]]]:
    """Evaluate every agent factory on routes x seeds.

    Args:
        agents: ``{row name: factory}`` (factories have ``build() -> agent``).
        routes: the evaluation routes.
        seeds: evaluation seeds (see `routes.episode_seed`).
        config: rollout settings.
        executor: any ``executor(fn, items)`` yielding results in order; default the
            collection's ``LocalExecutor(workers)`` (``SerialExecutor`` for one worker).
        workers: local worker processes when no executor is given.
        progress: a tqdm bar over episodes.

    Returns:
        ``{row: [record, ...]}`` sorted by (route order, seed).
    """
    config = config or RolloutConfig()
    if not agents:
        raise ValueError("evaluate expected at least one agent factory, got none")
    if not routes or not seeds:
        raise ValueError(f"evaluate expected routes and seeds, got {len(routes)} and {len(seeds)}")
    if executor is None:
        executor = LocalExecutor(workers)
    # Route-major order: each worker's first tasks spread over rows, so all rows progress together.
    tasks = [
        EpisodeTask(row, factory, route, int(s), config)
        for route in routes
        for s in seeds
        for row, factory in agents.items()
    ]
    bar = None
    if progress:
        bar = tqdm(total=len(tasks), desc="closed-loop episodes", unit="ep")
    out: dict[str, list[dict[str, Any]]] = {row: [] for row in agents}
    try:
        for row, record in executor(run_task, tasks):
            out[row].append(record)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{row} {record['route']} DS {record['driving_score']:.1f}")
    finally:
        if bar is not None:
            bar.close()
    order = {r.name: i for i, r in enumerate(routes)}
    for row in out:
        out[row].sort(key=lambda r: (order[r["route"]], r["seed"]))
    return out
