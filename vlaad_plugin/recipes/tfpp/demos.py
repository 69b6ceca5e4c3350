"""Fast expert demonstrations with hindsight labels: the TF++ recipe's policy data.

`vlaad_plugin.recipes.tfpp.episodes.collect_demonstrations` labels every stored state with
``PrivilegedExpert.plan`` — a roll-out on a deep copy of the env — which costs ~1 s per stored
row on a 2-core CPU (measured: 40 rows in 48 s on highway). When the *expert itself* drives, the
env is deterministic and the expert's plan from a state is exactly the trajectory it then drives,
so the same labels can be read off the episode in hindsight, for free: the waypoints of the row at
tick ``t`` are the ego's positions at ticks ``t + every, ..., t + W * every`` in the ego frame at
``t`` (x forward, y left; the last position held when the episode ends first, as
``episodes.collect_demonstrations`` does), and the target speed is the ego's speed
``target_horizon_s`` later (the expert's ``label`` definition). The rows have the columns of
`vlaad_plugin.recipes.tfpp.dataset.DrivingDataset` and ``source = 0`` (expert).

States visited by a *policy* (DAgger) still need the expert's plan: `DaggerTask` /
`dagger_episode` label them with ``PrivilegedExpert.label``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from vlaad_plugin.executors import SerialExecutor
from vlaad_plugin.policies.expert import PrivilegedExpert
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset
from vlaad_plugin.sim.env import ego_frame, make_env, render_frame
from vlaad_plugin.sim.navigation import navigation_command, route_target_point
from vlaad_plugin.sim.oracle import oracle_risk
from vlaad_plugin.strict import StrictConfig, check_int

__all__ = [
    "DemoTask",
    "DaggerTask",
    "hindsight_episode",
    "hindsight_demonstrations",
    "dagger_episode",
]


@dataclass(frozen=True)
class DemoTask(StrictConfig):
    """One expert episode to record.

    Attributes:
        scenario: ``vlaad_plugin.sim.SCENARIOS`` key.
        variant: scenario variant.
        seed: env reset seed.
        duration_s: seconds to drive at most.
        num_waypoints: waypoint labels per row.
        waypoint_every: ticks between waypoints (5 = 0.25 s at 20 Hz).
        store_every: ticks between stored rows (5 = 4 Hz frames).
        frame_size: rendered frame side.
        control_hz: control ticks per second.
        target_horizon_s: the target speed is the speed this long after the row.
    """

    scenario: str
    variant: int
    seed: int
    duration_s: float = 15.0
    num_waypoints: int = 8
    waypoint_every: int = 5
    store_every: int = DEFAULT_RATES.frame_stride
    frame_size: int = 128
    control_hz: int = int(DEFAULT_RATES.control_hz)
    target_horizon_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("num_waypoints", "waypoint_every", "store_every", "frame_size", "control_hz"):
            check_int(self, name, minimum=1)
        # Not check_float: duration_s keeps the type it was given (it only sets the tick count).
        if not (isinstance(self.duration_s, int | float) and 0 < self.duration_s < float("inf")):
            raise ValueError(f"DemoTask.duration_s: expected > 0 seconds, got {self.duration_s!r}")


def hindsight_episode(task: DemoTask) -> dict[str, Any]:
    """Drive one expert episode; returns column arrays (``episode`` = 0) plus ``crashed``.

    Crashed episodes return no rows (their last seconds would teach the crash).
    """
    env = make_env(
        task.scenario,
        variant=task.variant,
        frame_size=task.frame_size,
        control_hz=task.control_hz,
        simulation_hz=task.control_hz,
        observation="none",
        duration_s=task.duration_s + 1.0,
    )
    expert = PrivilegedExpert()
    positions, headings, speeds, frames, stored, targets_tp = [], [], [], [], [], []
    oracles: list[float] = []
    crashed = False
    try:
        env.reset(seed=task.seed)
        expert.reset()
        command = navigation_command(env)
        for tick in range(int(round(task.duration_s * task.control_hz))):
            ego = env.unwrapped.vehicle
            positions.append(np.array(ego.position, dtype=np.float64))
            headings.append(float(ego.heading))
            speeds.append(float(ego.speed))
            if tick % task.store_every == 0:
                frames.append(render_frame(env))
                stored.append(tick)
                targets_tp.append(route_target_point(env))
                oracles.append(oracle_risk(env))  # the diagnosis rows' risk (reads, never steps)
            _, _, terminated, truncated, info = env.step(expert.act(env))
            if info.get("crashed") or info.get("infractions"):
                crashed = True
                break
            if terminated or truncated:
                break
        ego = env.unwrapped.vehicle
        positions.append(np.array(ego.position, dtype=np.float64))
        speeds.append(float(ego.speed))
    finally:
        env.close()
    empty = {"crashed": crashed, "rows": 0}
    if crashed or not stored:
        return empty
    pos = np.stack(positions)  # (T + 1, 2): the pose before every tick and after the last
    last = len(pos) - 1
    ahead = max(1, round(task.target_horizon_s * task.control_hz))
    wps, targets = [], []
    for t in stored:
        idx = np.minimum(t + task.waypoint_every * np.arange(1, task.num_waypoints + 1), last)
        wps.append(ego_frame(pos[t], headings[t], pos[idx]).astype(np.float32))  # (W, 2)
        targets.append(max(0.0, speeds[min(t + ahead, last)]))
    n = len(stored)
    return {
        "crashed": False,
        "rows": n,
        "frames": np.stack(frames),
        "speed": np.asarray([speeds[t] for t in stored], np.float32),
        "command": np.full(n, command, np.int64),
        "waypoints": np.stack(wps),
        "target_speed": np.asarray(targets, np.float32),
        "episode": np.zeros(n, np.int64),
        "tick": np.asarray(stored, np.int64),
        "target_point": np.stack(targets_tp),
        "source": np.zeros(n, np.int64),
        "oracle_risk": np.asarray(oracles, np.float32),
    }


def hindsight_demonstrations(
    tasks: Sequence[DemoTask], *, executor: Any = None, progress: bool = True
):
    """Run ``tasks`` (in ``executor``, default this process) -> `vlaad_plugin.recipes.tfpp.dataset.DrivingDataset`.

    Returns:
        ``(dataset, info)`` with ``info = {"episodes", "crashed", "rows"}``.
    """
    if not tasks:
        raise ValueError("hindsight_demonstrations expected at least one task, got none")
    executor = executor or SerialExecutor()  # any executor(fn, items) -> results in order
    bar = None
    if progress:
        bar = tqdm(total=len(tasks), desc="expert demonstrations", unit="ep")
    parts, crashed = [], 0
    try:
        for out in executor(_run_any, list(tasks)):
            crashed += int(out["crashed"])
            if out["rows"]:
                parts.append(out)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    if not parts:
        raise RuntimeError(f"every one of {len(tasks)} episodes gave no rows: no demonstrations")
    keys = (
        "frames",
        "speed",
        "command",
        "waypoints",
        "target_speed",
        "episode",
        "tick",
        "target_point",
        "source",
        "oracle_risk",
    )
    arrays = {}
    for k in keys:
        cols = [p[k] + i if k == "episode" else p[k] for i, p in enumerate(parts)]
        arrays[k] = np.concatenate(cols)
    info = {"episodes": len(tasks), "crashed": crashed, "rows": int(len(arrays["frames"]))}
    kinds = sorted({type(t).__name__ for t in tasks})
    meta = {"tasks": kinds, **info}
    return DrivingDataset(arrays, meta), info


@dataclass(frozen=True)
class DaggerTask(StrictConfig):
    """One DAgger episode: a policy drives, the expert's plan labels the stored states.

    Attributes:
        agent: a picklable factory of the closed-loop agent that drives (``build()`` -> an agent
            with ``reset()`` and ``act(env, frame)``, `vlaad_plugin.closedloop.rollout`'s
            protocol): the recipe's pretrained checkpoint without a token
            (`vlaad_plugin.recipes.tfpp.agent.TFPPAgentFactory`), or, for the lever
            ``selfdagger``, a row's own risk-injected checkpoint with its risk source.
        demo: the scenario / seed / label settings (``DemoTask``).
    """

    agent: Any
    demo: DemoTask

    def __post_init__(self) -> None:
        if not callable(getattr(self.agent, "build", None)):
            raise TypeError(
                f"DaggerTask.agent: expected an agent factory with build(), got {self.agent!r}"
            )


def dagger_episode(task: DaggerTask) -> dict[str, Any]:
    """States visited by ``task.agent``, labelled by ``PrivilegedExpert.label`` (waypoints, target
    speed) plus the route target point; ``source = 1``. A crash ends the episode; the states up
    to it are kept (the expert's labels there say how to avoid it)."""
    d = task.demo
    agent = task.agent.build()
    env = make_env(
        d.scenario,
        variant=d.variant,
        frame_size=d.frame_size,
        control_hz=d.control_hz,
        simulation_hz=d.control_hz,
        observation="none",
        duration_s=d.duration_s + 1.0,
    )
    expert = PrivilegedExpert()
    cols: dict[str, list] = {
        k: []
        for k in (
            "frames",
            "speed",
            "waypoints",
            "target_speed",
            "tick",
            "target_point",
            "oracle_risk",
        )
    }
    crashed = False
    horizon = d.num_waypoints * d.waypoint_every
    try:
        env.reset(seed=d.seed)
        agent.reset()
        command = navigation_command(env)
        for tick in range(int(round(d.duration_s * d.control_hz))):
            frame = render_frame(env)
            tp = route_target_point(env)
            speed = float(env.unwrapped.vehicle.speed)
            if tick % d.store_every == 0:
                lab = expert.label(env, horizon_ticks=horizon, every=d.waypoint_every)
                wp = np.asarray(lab["waypoints"], np.float32).reshape(-1, 2)
                if len(wp) < d.num_waypoints:
                    wp = np.concatenate([wp, np.repeat(wp[-1:], d.num_waypoints - len(wp), 0)])
                cols["frames"].append(frame)
                cols["speed"].append(speed)
                cols["waypoints"].append(wp[: d.num_waypoints])
                cols["target_speed"].append(float(lab["target_speed"]))
                cols["tick"].append(tick)
                cols["target_point"].append(tp)
                cols["oracle_risk"].append(oracle_risk(env))
            action = agent.act(env, frame)  # (it reads the same command, speed and target point)
            _, _, terminated, truncated, info = env.step(action)
            if info.get("crashed") or info.get("infractions"):
                crashed = True
                break
            if terminated or truncated:
                break
    finally:
        env.close()
    n = len(cols["frames"])
    if n == 0:
        return {"crashed": crashed, "rows": 0}
    return {
        "crashed": crashed,
        "rows": n,
        "frames": np.stack(cols["frames"]),
        "speed": np.asarray(cols["speed"], np.float32),
        "command": np.full(n, command, np.int64),
        "waypoints": np.stack(cols["waypoints"]).astype(np.float32),
        "target_speed": np.asarray(cols["target_speed"], np.float32),
        "episode": np.zeros(n, np.int64),
        "tick": np.asarray(cols["tick"], np.int64),
        "target_point": np.stack(cols["target_point"]).astype(np.float32),
        "source": np.ones(n, np.int64),
        "oracle_risk": np.asarray(cols["oracle_risk"], np.float32),
    }


def _run_any(task):
    return dagger_episode(task) if isinstance(task, DaggerTask) else hindsight_episode(task)
