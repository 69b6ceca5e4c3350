"""Shards: one episode each (split, scenario, variant, role, seed), collected by a pure function.

`collect_shard(config, shard, out_dir)` runs one episode, writes its clips' frames under
``out_dir/clips/`` (atomically) and returns their `ClipRecord`s; it touches nothing else, so any
executor (the local process pool, Ray) can run shards anywhere and in any order. Same config and
shard -> identical records and frames.
"""

from __future__ import annotations

import importlib
import json
import os
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vlaad_plugin.collect.captions import Captioner, OllamaClient, frame_facts
from vlaad_plugin.collect.clips import collision_cuts, normal_windows, position_range
from vlaad_plugin.collect.config import CollectConfig
from vlaad_plugin.data.manifest import SIM_SOURCE, ClipRecord
from vlaad_plugin.data.video import write_frames
from vlaad_plugin.policies.expert import DegradedExpert, PrivilegedExpert
from vlaad_plugin.sim import (
    StockCamera,
    get_scenario,
    make_env,
    render_camera,
    render_frame,
    stock_camera,
)
from vlaad_plugin.sim.oracle import OracleConfig, oracle_risk

__all__ = [
    "Shard",
    "ShardResult",
    "make_shards",
    "collect_shard",
    "run_shard",
    "make_agent",
    "shard_cameras",
]

ROLES = ("failure", "normal")
# test seeds sit in ranges no other split or role uses (val normal: 7.5 M, closed loop: 9 M)
_SPLIT_SEED = {"train": 0, "val": 5_000_000, "test": 3_000_000}
_ROLE_SEED = {"failure": 0, "normal": 2_500_000}


@dataclass(frozen=True)
class Shard:
    """One episode to collect."""

    split: str
    scenario: str
    variant: int
    role: str
    seed: int
    agents: int = 1

    @property
    def shard_id(self) -> str:
        tail = f"-x{self.agents}" if self.agents > 1 else ""
        return f"{self.split}-{self.scenario}-v{self.variant}-{self.role}-s{self.seed}{tail}"


@dataclass
class ShardResult:
    """What a shard produced: its records and counters for the dataset card and benchmarks."""

    shard_id: str
    records: list[ClipRecord] = field(default_factory=list)
    stats: dict = field(default_factory=dict)


def make_shards(config: CollectConfig) -> list[Shard]:
    """All shards of a collection, in a fixed order (the manifest's order)."""
    shards = []
    for split, variants, n_fail, n_norm, n_multi in (
        (
            "train",
            config.train_variants,
            config.failure_episodes,
            config.normal_episodes,
            config.multi_agent_episodes,
        ),
        (
            "val",
            config.val_variants,
            config.val_failure_episodes,
            config.val_normal_episodes,
            config.val_multi_agent_episodes,
        ),
        (
            "test",
            config.test_variants,
            config.test_failure_episodes,
            config.test_normal_episodes,
            0,
        ),
    ):
        for scenario in config.scenarios:
            for variant in variants:
                for role, n in (("failure", n_fail), ("normal", n_norm)):
                    for ep in range(n):
                        seed = (
                            config.seed * 10_000_000
                            + _SPLIT_SEED[split]
                            + _ROLE_SEED[role]
                            + variant * 100_000
                            + ep
                        )
                        shards.append(Shard(split, scenario, variant, role, seed % (2**31 - 1)))
        for scenario in config.multi_agent_scenarios if n_multi else ():
            for variant in variants:
                for ep in range(n_multi):
                    seed = (
                        config.seed * 10_000_000
                        + _SPLIT_SEED[split]
                        + 1_500_000
                        + variant * 100_000
                        + ep
                    )
                    shards.append(
                        Shard(
                            split,
                            scenario,
                            variant,
                            "failure",
                            seed % (2**31 - 1),
                            config.multi_agents,
                        )
                    )
    return shards


def make_agent(config: CollectConfig, shard: Shard):
    """The failing agent of a failure shard (any ``agent(env) -> action`` callable)."""
    if config.failing_agent == "degraded":
        return DegradedExpert(seed=shard.seed)
    if config.failing_agent == "expert":
        return PrivilegedExpert()
    module, _, name = config.failing_agent.partition(":")
    factory = getattr(importlib.import_module(module), name)
    checkpoint = config.failing_agent_checkpoint
    agent = factory(seed=shard.seed, **({"checkpoint": checkpoint} if checkpoint else {}))
    if not callable(agent):
        raise TypeError(
            f"failing_agent factory {config.failing_agent!r} returned a non-callable {type(agent).__name__}"
        )
    return agent


def _rng(config: CollectConfig, shard: Shard, salt: str) -> np.random.Generator:
    key = zlib.crc32(f"{shard.shard_id}|{salt}".encode())
    return np.random.default_rng([config.seed, key])


def shard_cameras(config: CollectConfig, shard: Shard) -> list[StockCamera | None]:
    """The cameras filming a shard's episode (None: the sim render), drawn from the seed."""
    if config.camera == "sim":
        return [None]
    cam = stock_camera(
        shard.scenario,
        scaling_range=config.camera_scaling_range,
        centering_jitter=config.camera_centering_jitter,
        rng=_rng(config, shard, "camera"),
    )
    return [cam] if config.camera == "stock" else [None, cam]


def _film(env, cameras, vehicle) -> list[np.ndarray]:
    """One frame per camera of the env's current state, centred on ``vehicle``."""
    return [
        render_frame(env, vehicle=vehicle)
        if cam is None
        else render_camera(env, cam, vehicle=vehicle)
        for cam in cameras
    ]


def _oracle(env, vehicle, configs: tuple[OracleConfig, ...]) -> float:
    """The filmed vehicle's privileged oracle risk now (the mean over ``configs``), rounded for
    the manifest (a crashed vehicle has no risk left to predict: 1)."""
    if vehicle.crashed:
        return 1.0
    risks = [oracle_risk(env, c, vehicle=vehicle) for c in configs]
    return round(sum(risks) / len(risks), 4)


def _json_safe(obj):
    return json.loads(
        json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    )


def _agent_for(config: CollectConfig, shard: Shard, k: int):
    if shard.role == "normal":
        return PrivilegedExpert()
    if shard.agents == 1:
        return make_agent(config, shard)
    return make_agent(
        config,
        Shard(shard.split, shard.scenario, shard.variant, shard.role, shard.seed * 16 + k, 1),
    )


def _episode(config: CollectConfig, shard: Shard, max_s: float, post_frames: int, cameras):
    """Run one episode; per controlled vehicle: frames (one list per camera per frame), facts
    and first collision (or None)."""
    fps = config.frame_hz
    n = shard.agents
    kwargs = dict(
        seed=shard.seed,
        variant=shard.variant,
        frame_size=config.frame_size,
        rates=config.rates,
        simulation_hz=config.simulation_hz,
        duration_s=max_s + post_frames / fps + 1.0,
    )
    agents = [_agent_for(config, shard, k) for k in range(n)]
    for a in agents:
        if hasattr(a, "reset"):
            a.reset()
    if n == 1:
        env = make_env(shard.scenario, observation="none", terminate_on_collision=False, **kwargs)
        env.reset()
        penv = None
    else:  # through the PettingZoo wrapper: one clip stream per controlled vehicle
        from vlaad_plugin.sim.multiagent import parallel_env  # optional extra (pettingzoo)

        seed = kwargs.pop("seed")
        penv = parallel_env(shard.scenario, n_agents=n, token=None, **kwargs)
        penv.reset(seed=seed)
        env = penv.env
    vehicles = list(env.unwrapped.controlled_vehicles)
    stride = env.frame_stride
    frames = [[_film(env, cameras, v if n > 1 else None)] for v in vehicles]
    facts = [[frame_facts(env, k)] for k in range(n)]
    oracle_configs = config.oracle_configs()
    oracle = [[_oracle(env, v, oracle_configs)] for v in vehicles] if config.record_oracle else None
    collisions: list[dict | None] = [None] * n
    ticks = 0
    while True:
        actions = [agents[k].act(env, k) if n > 1 else agents[k](env) for k in range(n)]
        if penv is not None and penv.agents:
            names = penv.possible_agents
            live = {names[k]: actions[k] for k in range(n) if names[k] in penv.agents}
            _, _, _, truncs, infos = penv.step(live)
            new = [e for a in infos.values() for e in a["infractions"]]
            truncated = any(truncs.values())
        else:  # single agent, or every agent has finished: keep filming the aftermath
            act = tuple(
                np.zeros(2, np.float32) if vehicles[k].crashed else actions[k] for k in range(n)
            )
            _, _, _, truncated, info = env.step(act if n > 1 else act[0])
            new = info["infractions"]
        ticks += 1
        for e in new:
            k = e["agent"]
            if collisions[k] is None and not e["secondary"]:
                collisions[k] = e
        if ticks % stride == 0:
            for k, v in enumerate(vehicles):
                frames[k].append(_film(env, cameras, v if n > 1 else None))
                facts[k].append(frame_facts(env, k))
                if oracle is not None:
                    oracle[k].append(_oracle(env, v, oracle_configs))
        n_frames = len(frames[0])
        done = [c is not None and n_frames > c["frame"] + post_frames for c in collisions]
        if shard.role == "failure" and all(done):
            break
        if env.unwrapped.time >= max_s - 1e-9 and all(
            d or c is None for d, c in zip(done, collisions, strict=True)
        ):
            break
        if truncated:  # `terminated` is only "arrived": keep driving to fill the clip
            break
    sim_s = float(env.unwrapped.time)
    scenario_config = env.scenario_config
    (penv or env).close()
    ep = {"sim_s": round(sim_s, 3), "ticks": ticks, "scenario_config": scenario_config}
    if oracle is not None:
        ep["oracle_risk"] = oracle  # per vehicle, per frame
    return frames, facts, collisions, ep


def run_shard(
    config: CollectConfig,
    shard: Shard,
    out_dir: str | os.PathLike,
    *,
    captioner: Captioner | None = None,
) -> ShardResult:
    """Run one shard's episode, write its clips' frames and return records + counters."""
    L = config.clip_frames
    fps = config.frame_hz
    post_frames = L - position_range(L, *config.aug_range, in_seconds=False, fps=fps)[0]
    max_s = config.failure_max_s if shard.role == "failure" else config.normal_episode_s
    cameras = shard_cameras(config, shard)
    all_frames, all_facts, collisions, ep = _episode(config, shard, max_s, post_frames, cameras)
    captioner = captioner or _default_captioner(config)
    films = [_ShardClips(config, shard, Path(out_dir), ep, captioner, cam) for cam in cameras]
    stats = {
        "episode_frames": sum(len(f) for f in all_frames),
        "sim_s": ep["sim_s"],
        "ticks": ep["ticks"],
        "collision": any(c is not None for c in collisions),
        "collisions": sum(c is not None for c in collisions),
        "agents": shard.agents,
        "dropped_cuts": 0,
        "events": 0,
        "role": shard.role,
        "split": shard.split,
    }
    for k in range(shard.agents):
        facts, collision = all_facts[k], collisions[k]
        if collision is not None:
            stats["events"] += 1
        usable = len(all_frames[k])
        if collision is not None:
            usable = max(0, int(collision["frame"]) - 2 * int(fps))
        # normal clips: the expert's drives and (failing_normal_clips) the failing agent's
        # collision-free stretches, so the driving agent does not give the label away
        limit = config.normal_clips_per_episode
        if shard.role != "normal":
            limit = config.failing_normal_clips
        for c, clips in enumerate(films):  # the same cuts and captions for every camera
            frames = [f[c] for f in all_frames[k]]
            if collision is not None:
                dropped = clips.collision_clips(k, frames, facts, collision)
                stats["dropped_cuts"] += dropped if c == 0 else 0
            if limit:
                clips.normal_clips(k, frames, facts, usable, limit)
    records = [r for clips in films for r in clips.records]
    stats["clips"] = len(records)
    stats["llm_captions"] = captioner.llm_captions
    return ShardResult(shard.shard_id, records, stats)


class _ShardClips:
    """Cuts, writes and records the clips of one shard's episode (per controlled vehicle).

    The cut and caption generators are drawn in episode order (vehicle by vehicle, collision
    clips before normal ones), so a shard's clips are a pure function of config and shard; each
    camera gets its own generators, so every camera's clips are cut alike.
    """

    def __init__(self, config: CollectConfig, shard: Shard, out_dir: Path, ep, captioner,
                 camera: StockCamera | None = None):  # fmt: skip
        self.config, self.shard, self.out_dir, self.ep = config, shard, out_dir, ep
        self.captioner = captioner
        self.camera = camera
        self.road_type = get_scenario(shard.scenario).road_type
        self.agent_name = (config.failing_agent if shard.role == "failure" else "expert").split(
            ":"
        )[-1]
        self.rng = _rng(config, shard, "cuts")
        self.cap_rng = _rng(config, shard, "captions")
        self.records: list[ClipRecord] = []
        (out_dir / "clips").mkdir(parents=True, exist_ok=True)
        L, fps = config.clip_frames, config.frame_hz
        self.base_range = position_range(L, *config.base_range_s, in_seconds=True, fps=fps)
        self.aug_range = position_range(L, *config.aug_range, in_seconds=False, fps=fps)

    def _base(self, k: int) -> str:
        shard = self.shard
        base = f"{shard.split}-{shard.scenario}-v{shard.variant}-s{shard.seed}"
        base += "" if self.camera is None else f"-{self.camera.family}"
        return base + (f"-a{k}" if shard.agents > 1 else "")

    def _emit(self, k: int, frames, clip_id: str, start: int, **fields) -> None:
        config, shard = self.config, self.shard
        L, fps = config.clip_frames, config.frame_hz
        rel = f"clips/{clip_id}{config.frame_format}"
        write_frames(np.stack(frames[start : start + L]), self.out_dir / rel, fps=fps)
        meta = {
            "episode_start_frame": start,
            "episode_frames": len(frames),
            "frame_size": config.frame_size,
            "simulation_hz": float(config.simulation_hz),
        }
        if shard.agents > 1:
            meta.update({"agent_index": k, "controlled_vehicles": shard.agents})
        if "oracle_risk" in self.ep:
            meta["oracle_risk"] = self.ep["oracle_risk"][k][start : start + L]
        source = SIM_SOURCE if shard.agents == 1 else f"{SIM_SOURCE}-multiagent"
        if self.camera is not None:
            meta["frame_size"] = [self.camera.screen_height, self.camera.screen_width]
            meta["camera"] = self.camera.to_dict()
            source += f"-{self.camera.family}"
        elif config.camera != "sim":  # say which clips of a mixed collection are the sim's
            meta["camera"] = {"family": "sim", "frame_size": config.frame_size}
        common = {
            "split": shard.split,
            "num_frames": L,
            "fps": float(fps),
            "control_hz": float(config.control_hz),
            "source": source,
            "agent": self.agent_name,
            "scenario": self.ep["scenario_config"],
            "seed": shard.seed,
        }
        self.records.append(ClipRecord(clip_id=clip_id, frames=rel, meta=meta, **common, **fields))

    def collision_clips(self, k: int, frames, facts, collision) -> int:
        """The base cut and the augmented re-cuts of vehicle ``k``'s collision; returns the
        number of cuts dropped (too close to the episode's ends)."""
        L, base = self.config.clip_frames, self._base(k)
        c = min(int(collision["frame"]), len(frames) - 1)
        cuts, dropped = collision_cuts(
            c,
            len(frames),
            clip_frames=L,
            base_range=self.base_range,
            aug_range=self.aug_range,
            augment=self.config.augment,
            rng=self.rng,
        )
        infraction = _json_safe(collision)
        infraction["scenario_type"] = self.shard.scenario
        pre = facts[max(0, c - L) : c + 1]
        caption = self.captioner.collision(infraction, pre, self.road_type, self.cap_rng)
        for cut in cuts:
            suffix = "c0" if cut.index == 0 else f"c0a{cut.index}"
            self._emit(k, frames, f"{base}-{suffix}", cut.start, label="collision",
                       caption=caption, collision_frame=cut.position, augmented=cut.augmented,
                       parent_id=f"{base}-c0", infraction=infraction)  # fmt: skip
        return dropped

    def normal_clips(self, k: int, frames, facts, usable: int, limit: int) -> None:
        """Up to ``limit`` normal windows of vehicle ``k`` in its first ``usable`` frames."""
        config, base = self.config, self._base(k)
        for cut in normal_windows(
            usable,
            clip_frames=config.clip_frames,
            stride=config.normal_stride_frames,
            limit=limit,
        ):
            window = facts[cut.start : cut.start + config.clip_frames]
            caption = self.captioner.normal(window, self.road_type, self.cap_rng)
            self._emit(k, frames, f"{base}-n{cut.index}", cut.start, label="normal",
                       caption=caption, parent_id=f"{base}-n")  # fmt: skip


def collect_shard(
    config: CollectConfig, shard: Shard, out_dir: str | os.PathLike
) -> list[ClipRecord]:
    """Run one shard and return its clip records (frames are written under ``out_dir/clips``)."""
    return run_shard(config, shard, out_dir).records


_CAPTIONERS: dict[str, Captioner] = {}


def _default_captioner(config: CollectConfig) -> Captioner:
    key = f"{config.captions}|{config.ollama_url}|{config.ollama_models}"
    if key not in _CAPTIONERS:  # one per process: an unreachable server warns once
        client = (
            OllamaClient(config.ollama_url, config.ollama_models)
            if config.captions == "ollama"
            else None
        )
        _CAPTIONERS[key] = Captioner(client)
    return _CAPTIONERS[key]


def shard_task(args: tuple[dict, dict, str]) -> dict:
    """Picklable task for executors: (config dict, shard dict, out_dir) -> JSON-safe result."""
    config_d, shard_d, out_dir = args
    config = CollectConfig.from_dict(config_d)
    result = run_shard(config, Shard(**shard_d), out_dir)
    return {
        "shard_id": result.shard_id,
        "records": [r.to_json() for r in result.records],
        "stats": result.stats,
    }


def shard_to_dict(shard: Shard) -> dict:
    return asdict(shard)
