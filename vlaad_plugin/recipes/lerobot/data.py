"""The LeRobot recipe's data: highway-env expert demonstrations as a local, offline
``LeRobotDataset``.

Layout (LeRobot v3 format, ``use_videos=False``, one frame per policy step):

* ``observation.image`` — ``(H, W, 3)`` uint8 top-down render centred on the ego vehicle;
* ``observation.state`` — :data:`STATE_NAMES` (speed m/s, heading relative to the lane rad, lateral
  lane offset m: the ego's own state, localised on the map as a route planner does; no other
  actor's ground truth, which a camera-driven agent would not have), plus ``risk`` in [0, 1] as the
  last entry
  when a ``RiskToken`` is given (the token is stepped causally with the same frames);
* ``action`` — highway-env ``ContinuousAction`` ``(acceleration, steering)`` in [-1, 1].

Two sources: ``DemoConfig(scenario="highway")`` (or merge, roundabout, ...) drives the project's
scenarios (``vlaad_plugin.sim.make_env`` + ``render_frame``, crash colours neutralised) with the
privileged expert (``vlaad_plugin.policies.expert.PrivilegedExpert``); ``scenario=None`` uses a
plain highway-env id with :class:`IDMShadowExpert` (highway-env's own IDM/MOBIL deciding for the
ego). Both drive through continuous actions, so no discrete meta-actions leak into the data.
LeRobot's own training code reads the result with ``LeRobotDataset(repo_id, root=root)``.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write_text
from vlaad_plugin.policies.expert import PrivilegedExpert
from vlaad_plugin.sim import SCENARIOS, make_env
from vlaad_plugin.sim import render_frame as sim_render
from vlaad_plugin.strict import StrictConfig, check_int, check_optional_int

__all__ = [
    "ACTION_NAMES",
    "DemoConfig",
    "IDMShadowExpert",
    "STATE_NAMES",
    "collect_episodes",
    "dataset_features",
    "ego_state",
    "make_demo_env",
    "use_policy_stats",
    "write_lerobot_dataset",
]

STATE_NAMES: tuple[str, ...] = ("speed", "heading", "lane_offset")
ACTION_NAMES: tuple[str, ...] = ("acceleration", "steering")
_ACC_RANGE = 5.0  # m/s², highway-env ContinuousAction default [-5, 5]
_STEER_RANGE = math.pi / 4  # rad, highway-env ContinuousAction default [-pi/4, pi/4]


@dataclass(frozen=True)
class DemoConfig(StrictConfig):
    """What to collect.

    Attributes:
        scenario: a ``vlaad_plugin.sim.SCENARIOS`` key (``highway``, ``merge``, ...) driven by the
            privileged expert; ``None`` uses ``env_id`` with :class:`IDMShadowExpert`.
        env_id: a straight-road highway-env id (``highway-fast-v0``, ``highway-v0``); only used
            when ``scenario`` is ``None``.
        episodes: number of episodes (>= 1).
        max_steps: policy steps per episode at most (>= 1).
        frame_size: square render size in pixels (32..512).
        policy_frequency: Hz of actions and frames (>= 1).
        simulation_frequency: Hz of physics; a whole multiple of ``policy_frequency``.
        vehicles_count: traffic vehicles (``None`` keeps the env's default).
        seed: episode ``i`` resets with ``seed + i``.
    """

    scenario: str | None = None
    env_id: str = "highway-fast-v0"
    episodes: int = 4
    max_steps: int = 40
    frame_size: int = 64
    policy_frequency: int = 4
    simulation_frequency: int = 12
    vehicles_count: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        check_int(self, "episodes", minimum=1, maximum=100_000)
        check_int(self, "max_steps", minimum=1, maximum=100_000)
        check_int(self, "frame_size", minimum=32, maximum=512)
        check_int(self, "policy_frequency", minimum=1, maximum=100)
        check_int(self, "simulation_frequency", minimum=1, maximum=1000)
        check_int(self, "seed")
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(
                "DemoConfig.simulation_frequency must be a whole multiple of policy_frequency, got "
                f"{self.simulation_frequency} and {self.policy_frequency} (for 4 Hz use 12 or 20)"
            )
        check_optional_int(self, "vehicles_count", minimum=0, maximum=200)
        if self.scenario is not None:
            if self.scenario not in SCENARIOS:
                raise ValueError(
                    f"DemoConfig.scenario must be one of {sorted(SCENARIOS)} or None, got "
                    f"{self.scenario!r}"
                )
        elif not isinstance(self.env_id, str) or not self.env_id.startswith("highway"):
            raise ValueError(
                f"DemoConfig.env_id must be a straight-road highway-env id such as "
                f"'highway-fast-v0', got {self.env_id!r}"
            )


def make_demo_env(cfg: DemoConfig) -> Any:
    """The env of ``cfg``: continuous actions, frames of ``cfg.frame_size`` at the policy rate."""
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # "dummy" renders black frames
    if cfg.scenario is not None:
        extra = {} if cfg.vehicles_count is None else {"vehicles_count": cfg.vehicles_count}
        return make_env(
            cfg.scenario,
            seed=cfg.seed,
            frame_size=cfg.frame_size,
            control_hz=cfg.policy_frequency,
            simulation_hz=cfg.simulation_frequency,
            frame_hz=cfg.policy_frequency,
            observation="none",
            **extra,
        )
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    config: dict[str, Any] = {
        "action": {"type": "ContinuousAction"},
        "policy_frequency": cfg.policy_frequency,
        "simulation_frequency": cfg.simulation_frequency,
        "screen_width": cfg.frame_size,
        "screen_height": cfg.frame_size,
        "scaling": 5.5 * cfg.frame_size / 150,
        "offscreen_rendering": True,
    }
    if cfg.vehicles_count is not None:
        config["vehicles_count"] = cfg.vehicles_count
    return gym.make(cfg.env_id, render_mode="rgb_array", config=config)


def render_frame(env: Any) -> np.ndarray:
    """One ``(H, W, 3)`` uint8 frame without leaving highway-env's auto-render flag on."""
    if hasattr(env, "spec") and type(env).__name__ == "CollideEnv":
        return sim_render(env)  # the project's renderer: crash colours neutralised
    frame = env.render()
    env.unwrapped.enable_auto_render = False  # else every sub-step is redrawn and discarded
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise RuntimeError(f"expected an (H, W, 3) frame from env.render(), got {frame.shape}")
    return frame


def ego_state(env: Any) -> np.ndarray:
    """``(3,)`` float32: :data:`STATE_NAMES` of the controlled vehicle (its own state only)."""
    base = env.unwrapped
    ego, road = base.vehicle, base.road
    lane = road.network.get_lane(ego.lane_index)
    s, lateral = lane.local_coordinates(ego.position)
    heading = (ego.heading - lane.heading_at(s) + math.pi) % (2 * math.pi) - math.pi
    return np.array([ego.speed, heading, lateral], dtype=np.float32)


class IDMShadowExpert:
    """Continuous-action expert: highway-env's IDM + MOBIL decide for the ego vehicle.

    A persistent ``IDMVehicle`` is synchronised to the ego's pose every step, takes the ego's
    place in ``road.vehicles`` while it decides (so it does not see the ego as its own leader),
    and its steering / acceleration are mapped to ``ContinuousAction``'s [-1, 1] ranges.
    """

    def __init__(self) -> None:
        self._shadow: Any = None
        self._dt = 1.0

    def reset(self) -> None:
        """Forget the shadow driver (call after every ``env.reset()``)."""
        self._shadow = None

    def _start(self, env: Any) -> None:
        from highway_env.vehicle.behavior import IDMVehicle

        base = env.unwrapped
        ego = base.vehicle
        lane_index = base.road.network.get_closest_lane_index(ego.position, ego.heading)
        self._shadow = IDMVehicle(
            base.road, ego.position.copy(), heading=ego.heading, speed=ego.speed,
            target_lane_index=lane_index, target_speed=ego.speed,
        )  # fmt: skip
        self._shadow.timer = 0.0
        self._dt = 1.0 / base.config["policy_frequency"]

    def __call__(self, env: Any) -> np.ndarray:
        if self._shadow is None:
            self._start(env)
        base = env.unwrapped
        ego, road, sh = base.vehicle, base.road, self._shadow
        sh.position = ego.position.copy()
        sh.heading, sh.speed = ego.heading, ego.speed
        sh.lane_index = road.network.get_closest_lane_index(sh.position, sh.heading)
        sh.lane = road.network.get_lane(sh.lane_index)
        sh.crashed = False
        sh.timer += self._dt
        idx = road.vehicles.index(ego)
        road.vehicles[idx] = sh
        try:
            sh.act()
        finally:
            road.vehicles[idx] = ego
        acc = float(np.clip(sh.action["acceleration"] / _ACC_RANGE, -1.0, 1.0))
        steer = float(np.clip(sh.action["steering"] / _STEER_RANGE, -1.0, 1.0))
        return np.array([acc, steer], dtype=np.float32)


def collect_episodes(
    cfg: DemoConfig,
    *,
    expert: Any = None,
    token: Any = None,
    env_factory: Callable[[DemoConfig], Any] = make_demo_env,
) -> Iterator[dict[str, np.ndarray]]:
    """Roll the expert out; yield one episode at a time.

    Args:
        cfg: what to collect.
        expert: object with ``reset()`` and ``act(env)`` or ``__call__(env)`` giving ``(2,)``
            actions in [-1, 1]; default ``PrivilegedExpert`` for a ``scenario``, else
            :class:`IDMShadowExpert`.
        token: optional ``RiskToken`` (one stream, reset per episode); its causal risk for step t
            (frames up to t) is stored as ``risk``.
        env_factory: builds the env from ``cfg``.

    Yields:
        ``{"image": (T, H, W, 3) uint8, "state": (T, 5) float32, "action": (T, 2) float32,
        "risk": (T,) float32 (only with a token), "crashed": () bool}``.
    """
    if expert is None:
        expert = PrivilegedExpert() if cfg.scenario is not None else IDMShadowExpert()
    act = expert.act if hasattr(expert, "act") else expert
    env = env_factory(cfg)
    try:
        for ep in range(cfg.episodes):
            env.reset(seed=cfg.seed + ep)
            if hasattr(expert, "reset"):
                expert.reset()
            if token is not None:
                token.reset()
            images, states, actions, risks = [], [], [], []
            crashed = False
            for _ in range(cfg.max_steps):
                frame = render_frame(env)
                images.append(frame)
                states.append(ego_state(env))
                if token is not None:
                    risks.append(float(token.step(frame)))
                action = np.asarray(act(env), dtype=np.float32).reshape(2)
                actions.append(action)
                _, _, terminated, truncated, info = env.step(action)
                crashed = bool(info.get("crashed", False))
                if terminated or truncated:
                    break
            episode = {
                "image": np.stack(images),
                "state": np.stack(states),
                "action": np.stack(actions),
                "crashed": np.array(crashed),
            }
            if token is not None:
                episode["risk"] = np.asarray(risks, dtype=np.float32)
            yield episode
    finally:
        env.close()


def dataset_features(
    frame_size: int, *, with_risk: bool, state_names: Sequence[str] = STATE_NAMES
) -> dict[str, dict[str, Any]]:
    """The ``LeRobotDataset.create`` feature spec of these demonstrations."""
    names = [*state_names, "risk"] if with_risk else list(state_names)
    return {
        "observation.image": {
            "dtype": "image",
            "shape": (frame_size, frame_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (len(names),), "names": names},
        "action": {"dtype": "float32", "shape": (2,), "names": list(ACTION_NAMES)},
    }


def write_lerobot_dataset(
    root: str | Path,
    episodes: Iterable[dict[str, np.ndarray]],
    *,
    fps: int,
    with_risk: bool = False,
    repo_id: str = "vlaad/highway-demos",
    task: str = "drive on the highway without collisions",
    overwrite: bool = False,
    state_names: Sequence[str] = STATE_NAMES,
) -> Any:
    """Write episodes (from :func:`collect_episodes`) as a local ``LeRobotDataset``.

    Written into a temporary sibling directory and moved into place at the end, so an interrupted
    run never leaves a half dataset at ``root``.

    Args:
        root: dataset directory (must not exist unless ``overwrite``).
        episodes: iterable of episode dicts; with ``with_risk`` each needs ``"risk"``.
        fps: frames per second recorded in the metadata (the policy frequency).
        with_risk: append ``risk`` as the last ``observation.state`` entry.
        repo_id: the dataset name stored in the metadata (nothing is uploaded).
        task: the language task stored with every frame.
        overwrite: replace an existing ``root``.
        state_names: the names of each episode's ``state`` columns (default :data:`STATE_NAMES`;
            the closed-loop pipeline appends the route's target point).

    Returns:
        The dataset re-opened read-only from ``root``.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True to replace it")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps must be an int >= 1, got {fps!r}")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp_parent = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    tmp = tmp_parent / "ds"
    try:
        ds = None
        for episode in episodes:
            image = np.asarray(episode["image"])
            if image.dtype != np.uint8 or image.ndim != 4 or image.shape[-1] != 3:
                raise ValueError(
                    f"episode image must be (T, H, W, 3) uint8, got {image.shape} {image.dtype}"
                )
            if image.shape[1] != image.shape[2]:
                raise ValueError(f"expected square frames, got {image.shape[1:3]}")
            state = np.asarray(episode["state"], dtype=np.float32)
            action = np.asarray(episode["action"], dtype=np.float32)
            length = len(image)
            if state.shape != (length, len(state_names)) or action.shape != (length, 2):
                raise ValueError(
                    f"expected state ({length}, {len(state_names)}) and action ({length}, 2), got "
                    f"{state.shape} and {action.shape}"
                )
            if with_risk:
                if "risk" not in episode:
                    raise ValueError("with_risk=True needs a 'risk' array per episode (a token)")
                risk = np.asarray(episode["risk"], dtype=np.float32).reshape(length, 1)
                state = np.concatenate([state, risk], axis=1)
            if ds is None:
                ds = LeRobotDataset.create(
                    repo_id,
                    fps=fps,
                    features=dataset_features(
                        image.shape[1], with_risk=with_risk, state_names=state_names
                    ),
                    root=tmp,
                    use_videos=False,
                    video_backend="pyav",  # no videos; skips probing a broken torchcodec
                )
            for t in range(length):
                ds.add_frame(
                    {
                        "observation.image": image[t],
                        "observation.state": state[t],
                        "action": action[t],
                        "task": task,
                    }
                )
            ds.save_episode()
        if ds is None:
            raise ValueError("expected at least one episode, got none")
        ds.finalize()
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)
    return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def use_policy_stats(root: str | Path, preprocessor: Any) -> Path:
    """Overwrite a dataset's ``meta/stats.json`` with a policy's normalisation stats.

    ``lerobot-train`` (re)builds the normaliser from the *dataset's* stats; writing the pretrained
    policy's (risk-patched) stats here first makes LeRobot's own training keep them. Keys the
    policy does not normalise keep the dataset's stats. Written atomically.

    Args:
        root: the dataset directory.
        preprocessor: the policy's input pipeline (e.g. from ``inject_risk_processors``).

    Returns:
        The path of the rewritten ``stats.json``.
    """
    import json

    from lerobot.datasets.io_utils import load_stats
    from lerobot.datasets.utils import serialize_dict
    from lerobot.processor.normalize_processor import _NormalizationMixin

    root = Path(root)
    stats = load_stats(root)
    if stats is None:
        raise FileNotFoundError(f"expected a LeRobotDataset with meta/stats.json at {root}")
    norm = next((s for s in preprocessor.steps if isinstance(s, _NormalizationMixin)), None)
    if norm is None or not norm.stats:
        raise ValueError("expected a preprocessor with a normaliser step holding stats, got none")
    for key, sub in norm.stats.items():
        if key in stats:
            width = stats[key].get("mean", next(iter(stats[key].values()))).shape
            theirs = np.asarray(sub.get("mean", next(iter(sub.values()))))
            if theirs.shape[-1:] != width[-1:]:
                raise ValueError(
                    f"policy stats for {key!r} have width {theirs.shape[-1:]}, the dataset's "
                    f"{width[-1:]}: dataset written with(out) risk for a policy without (with) it?"
                )
        merged = dict(stats.get(key, {}))
        merged.update({k: np.asarray(v, dtype=np.float64) for k, v in sub.items()})
        stats[key] = merged
    path = root / "meta" / "stats.json"
    atomic_write_text(path, json.dumps(serialize_dict(stats), indent=4))
    return path
