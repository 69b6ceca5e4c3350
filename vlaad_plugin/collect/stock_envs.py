"""Clips from highway-env's own registered envs, filmed by their own viewer (`vlaad collect-stock`).

`vlaad collect` films the project's worlds (`vlaad_plugin.sim`), with its render or with
highway-env's viewer. A plain ``gym.make("roundabout-v0", render_mode="rgb_array")`` agent sees
another world: the stock env's road, traffic and rendering defaults. This module collects that
world as a manifest `vlaad train` reads like any other (splits by seed, collision and normal clips,
captions, the camera in ``meta["camera"]``), so a scorer's heads or backbone can be trained for it.

Who drives: highway-env's own `IDMVehicle` (IDM + MOBIL along its route) takes the ego's place,
with lapses (`LAPSE`): after a grace period, onsets at a fixed rate, each a few seconds long,
during which it keeps its lane, ignores the traffic and accelerates. Every episode of every split
has the same driver, so a crash and a crash-free clip differ in how the episode went, never in who
drove. Collision clips are cut around the crash as `vlaad collect` cuts them (a base cut and
re-cuts); normal clips come from crash-free episodes and from the stretch of a crashing episode
that ends at least ``normal_margin_s`` before the crash. The viewer may zoom per episode
(``scaling_range``); the episode itself never depends on it. Worker processes film episodes side
by side; the main process writes the manifest and the log in collection order.

Output folder (resumable; a resume must use the same config)::

    manifest.jsonl        one ClipRecord per line (source "highway-env-stock-env")
    clips/<clip_id>.avi   lossless frames
    episodes.json         one entry per finished episode (seed, frames, crash): the resume log
    collect_config.json   the exact StockCollectConfig
    DATASET.md            the dataset card (clips per split, crashes per split and env)
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlaad_plugin._checks import check_number
from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.collect.captions import Captioner, frame_facts
from vlaad_plugin.collect.card import write_stock_card
from vlaad_plugin.collect.cli import parse_set
from vlaad_plugin.collect.clips import collision_cuts, normal_windows, position_range
from vlaad_plugin.data.manifest import STOCK_ENV_SOURCE as SOURCE
from vlaad_plugin.data.manifest import ClipRecord, ManifestWriter
from vlaad_plugin.data.video import write_frames
from vlaad_plugin.executors import LocalExecutor
from vlaad_plugin.sim.cameras import check_scaling_range, scaling_factor
from vlaad_plugin.strict import StrictConfig, check_choice, check_int

__all__ = [
    "CONTROL_HZ",
    "LAPSE",
    "ROAD_TYPES",
    "SOURCE",
    "StockCollectConfig",
    "StockEpisode",
    "collect_stock",
    "stock_episode",
]

ROAD_TYPES = {
    "highway-fast-v0": "motorway",
    "merge-v0": "motorway on-ramp",
    "roundabout-v0": "roundabout",
    "intersection-v0": "intersection",
}
"""The stock envs this module drives, with the road type their captions name."""
CONTROL_HZ = 4  # the policy clock (highway-env's default is 1 Hz for highway, 15 Hz elsewhere)
SIMULATION_HZ = 12
LAPSE = {"grace_s": 3.0, "rate_hz": 0.3, "duration_s": (2.0, 6.0), "acceleration": 3.0}
"""The ego's lapses: none before ``grace_s``, then onsets at ``rate_hz``, each lasting a uniform
``duration_s`` draw, at ``acceleration`` m/s^2. Chosen on crash rates of 16 probe seeds
(2000-2015: 10 highway-fast, 7 merge, 4 roundabout, 13 intersection crashes in 20 s)."""
DRIVERS = ("lapsing", "idm", "random")
_SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class StockEpisode:
    """One driven stock episode.

    Attributes:
        frames: (L, H, W, 3) uint8, the env's own ``render()`` at every policy tick.
        crash: index of the first frame showing the crash, or None.
        facts: per-frame scene facts (`frame_facts`), the captions' input.
        infraction: what the ego hit (type, frame, message, speeds), or None.
        camera: the viewer's settings (screen size, scaling, centering; ``StockCamera`` keys).
    """

    frames: np.ndarray
    crash: int | None
    facts: list
    infraction: dict | None
    camera: dict


def _lapsing_idm():
    """highway-env's `IDMVehicle` with a ``lapsing`` switch (see `LAPSE`)."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    class LapsingIDM(IDMVehicle):
        lapsing = False

        def act(self, action=None):
            if not self.lapsing or self.crashed:
                return super().act(action)
            self.follow_road()
            steer = self.steering_control(self.lane_index)
            steer = float(np.clip(steer, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
            Vehicle.act(self, {"steering": steer, "acceleration": LAPSE["acceleration"]})

    return LapsingIDM


def _what_was_hit(u, env_id: str, frame: int) -> dict:
    """The ego's infraction: the nearest other crashed vehicle or hit object."""
    from highway_env.vehicle.kinematics import Vehicle

    from vlaad_plugin.sim.env import ego_frame

    ego = u.vehicle
    others = [o for o in (*u.road.vehicles, *u.road.objects)
              if o is not ego and (getattr(o, "crashed", False) or getattr(o, "hit", False))]  # fmt: skip
    out = {"frame": frame, "ego_speed": round(float(ego.speed), 3), "scenario_type": env_id}
    if not others:
        return {**out, "type": "layout", "other_speed": 0.0, "rel_position": None,
                "message": f"Agent crashed at {ego.speed:.1f} m/s"}  # fmt: skip
    other = min(others, key=lambda o: float(np.linalg.norm(o.position - ego.position)))
    rel = [round(float(v), 2) for v in ego_frame(ego.position, ego.heading, other.position)]
    kind = "vehicle" if isinstance(other, Vehicle) else "layout"
    return {**out, "type": kind, "other_speed": round(float(getattr(other, "speed", 0.0)), 3),
            "rel_position": rel,
            "message": f"Agent collided against a {type(other).__name__} at {ego.speed:.1f} m/s"}  # fmt: skip


def stock_episode(
    env_id: str,
    seed: int,
    max_frames: int,
    *,
    driver: str = "lapsing",
    post_crash_frames: int = 0,
    scaling: float = 1.0,
) -> StockEpisode:
    """Drive one stock episode at 4 Hz and film it with the env's own viewer.

    Args:
        env_id: a registered highway-env id (`ROAD_TYPES` lists the ones collected).
        seed: the env's reset seed (also seeds the lapses and random actions).
        max_frames: frames at most before a crash (the episode also ends at the env's end).
        post_crash_frames: frames filmed after a crash (the env keeps running; highway-env
            stops a crashed vehicle where it is), so a clip can hold the crash mid-way.
        driver: ``"lapsing"`` (IDM with `LAPSE`), ``"idm"`` (IDM without lapses) or
            ``"random"`` (uniformly random meta-actions, no IDM). With IDM the ego is handed to
            highway-env's `IDMVehicle` (same pose, speed and lane; the IDLE actions sent are
            ignored): IDLE alone keeps its speed into the car ahead (15 of 16 highway-fast
            episodes crashed).
        scaling: the viewer's pixels per metre as a multiple of the env's stock value (the
            screen size and centring stay); the episode itself does not depend on it.

    Returns:
        A `StockEpisode`.
    """
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)
    from highway_env.vehicle.behavior import IDMVehicle

    if driver not in DRIVERS:
        raise ValueError(f"stock_episode: driver expected one of {DRIVERS}, got {driver!r}")
    if (
        isinstance(scaling, bool)
        or not isinstance(scaling, int | float)
        or not 0 < scaling < math.inf
    ):
        raise ValueError(f"stock_episode: scaling expected a finite number > 0, got {scaling!r}")
    # intersection-v0's reset sets IDMVehicle's class constants process-wide: restore them after
    # the episode, so each episode depends on its env id and seed only, never on the one before
    constants = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    env = gym.make(env_id, render_mode="rgb_array")
    try:
        if scaling != 1.0:
            u = env.unwrapped
            u.configure({"scaling": u.config["scaling"] * scaling})
        return _drive(env, env_id, seed, max_frames, driver, post_crash_frames)
    finally:
        env.close()
        for k, v in constants.items():
            setattr(IDMVehicle, k, v)


def _drive(env, env_id: str, seed: int, max_frames: int, driver: str, post: int) -> StockEpisode:
    env.unwrapped.configure({"policy_frequency": CONTROL_HZ, "simulation_frequency": SIMULATION_HZ})
    env.reset(seed=seed)
    u = env.unwrapped
    if driver != "random":
        idm = _lapsing_idm().create_from(u.vehicle)  # same pose, speed, lane; IDLE is ignored
        u.road.vehicles[u.road.vehicles.index(u.vehicle)] = idm
        u.controlled_vehicles[0] = idm  # u.vehicle: the viewer follows it, `crashed` reads it
    rng = np.random.default_rng(seed)
    lapse_rng = np.random.default_rng([seed, 7])
    dt, lapse_left = 1 / CONTROL_HZ, 0
    frames, facts, crash, infraction = [env.render()], [frame_facts(env)], None, None
    for t in range(max_frames - 1):
        if driver == "lapsing":
            ready = lapse_left == 0 and t * dt >= LAPSE["grace_s"]
            if ready and lapse_rng.random() < LAPSE["rate_hz"] * dt:
                lapse_left = int(lapse_rng.uniform(*LAPSE["duration_s"]) / dt)
            idm.lapsing = lapse_left > 0
            lapse_left = max(0, lapse_left - 1)
        action = int(rng.integers(env.action_space.n)) if driver == "random" else 1  # 1: IDLE
        _, _, terminated, truncated, info = env.step(action)
        frames.append(env.render())
        facts.append(frame_facts(env))
        if info.get("crashed"):
            crash = t + 1
            infraction = _what_was_hit(u, env_id, crash)
            break
        if terminated or truncated:
            break
    for _ in range(post if crash is not None else 0):
        env.step(1)
        frames.append(env.render())
        facts.append(frame_facts(env))
    cfg = u.config
    camera = {"env_id": env_id, "screen_width": int(cfg["screen_width"]),
              "screen_height": int(cfg["screen_height"]), "scaling": float(cfg["scaling"]),
              "centering_position": [float(v) for v in cfg["centering_position"]],
              "family": "stock"}  # fmt: skip
    return StockEpisode(np.stack(frames), crash, facts, infraction, camera)


@dataclass(frozen=True)
class StockCollectConfig(StrictConfig):
    """Everything that determines a stock-env collection (same config -> identical manifest).

    Attributes:
        env_ids: stock envs to drive (keys of `ROAD_TYPES`).
        train_seeds / val_seeds / test_seeds: ``(first, count)`` reset seeds per env and split;
            the ranges must not overlap (``count`` 0: no such split). Keep them off seeds you
            evaluate on (`benchmarks/bench_cameras.py` uses 1000-1095, its lapse probe 2000-2015).
        max_frames: frames per episode at most before a crash (80 = 20 s at 4 Hz).
        clip_frames: frames per clip.
        augment: re-cuts per crash with the crash at a uniform position in ``aug_range``
            (fractions of the clip); the base cut puts it within ``base_range_s`` seconds.
        normal_clips_per_episode / normal_stride_frames: normal windows per episode (every this
            many frames, at most this many), from crash-free episodes and from the part of a
            crashing episode that ends ``normal_margin_s`` before the crash.
        driver: who drives (`stock_episode`); ``"lapsing"`` keeps the driver the same for
            collision and normal clips.
        scaling_range: each episode's viewer scaling is the env's stock scaling times a factor
            drawn log-uniformly from this range, from the env and seed alone (``(1, 1)``: stock
            exactly; `episode_scaling`).
        frame_format: ``".avi"`` (lossless PNG-in-AVI), ``".mkv"`` or ``""`` (PNG folder).
    """

    env_ids: tuple[str, ...] = tuple(ROAD_TYPES)
    train_seeds: tuple[int, int] = (3000, 48)
    val_seeds: tuple[int, int] = (4000, 16)
    test_seeds: tuple[int, int] = (5000, 0)
    max_frames: int = 80
    clip_frames: int = 40
    augment: int = 5
    base_range_s: tuple[float, float] = (2.5, 7.5)
    aug_range: tuple[float, float] = (0.1, 0.9)
    normal_clips_per_episode: int = 2
    normal_stride_frames: int = 20
    normal_margin_s: float = 2.0
    driver: str = "lapsing"
    scaling_range: tuple[float, float] = (1.0, 1.0)
    frame_format: str = ".avi"

    def __post_init__(self) -> None:
        for name in ("env_ids", "train_seeds", "val_seeds", "test_seeds", "base_range_s",
                     "aug_range", "scaling_range"):  # fmt: skip
            if isinstance(getattr(self, name), list):  # from JSON
                object.__setattr__(self, name, tuple(getattr(self, name)))
        bad = [e for e in self.env_ids if e not in ROAD_TYPES]
        if not self.env_ids or bad:
            raise ValueError(
                f"StockCollectConfig.env_ids: expected names from {sorted(ROAD_TYPES)}, got "
                f"{list(self.env_ids)}"
            )
        ranges = []
        for split in _SPLITS:
            seeds = getattr(self, f"{split}_seeds")
            if len(seeds) != 2 or not all(isinstance(v, int) and v >= 0 for v in seeds):
                raise ValueError(
                    f"StockCollectConfig.{split}_seeds: expected (first, count), two ints >= 0, "
                    f"got {seeds!r}"
                )
            if seeds[1]:
                ranges.append((seeds[0], seeds[0] + seeds[1], split))
        ranges.sort()
        for (_, end, a), (start, _, b) in zip(ranges, ranges[1:], strict=False):
            if start < end:
                raise ValueError(f"StockCollectConfig: the {a} and {b} seeds overlap")
        if not any(r[2] == "train" for r in ranges):
            raise ValueError("StockCollectConfig.train_seeds: expected at least one episode")
        for name, lo, hi in (("max_frames", 2, 10_000), ("clip_frames", 2, 10_000),
                             ("augment", 0, 100), ("normal_clips_per_episode", 0, 10_000),
                             ("normal_stride_frames", 1, 10_000)):  # fmt: skip
            check_int(self, name, minimum=lo, maximum=hi)
        if self.clip_frames > self.max_frames:
            raise ValueError(
                f"StockCollectConfig: clip_frames ({self.clip_frames}) exceeds max_frames "
                f"({self.max_frames})"
            )
        check_number(self, "normal_margin_s", minimum=0.0)
        check_choice(self, "driver", DRIVERS)
        check_scaling_range(self, "scaling_range")
        check_choice(self, "frame_format", (".avi", ".mkv", ""))  # "": a PNG folder
        # the clip rules fail here, not after the first episode
        position_range(self.clip_frames, *self.base_range_s, in_seconds=True, fps=CONTROL_HZ)
        position_range(self.clip_frames, *self.aug_range, in_seconds=False, fps=CONTROL_HZ)

    @property
    def post_crash_frames(self) -> int:
        """Frames filmed after a crash: enough for a re-cut with the crash at the earliest
        position ``aug_range`` allows (as `vlaad collect` films past a collision)."""
        lo = position_range(self.clip_frames, *self.aug_range, in_seconds=False, fps=CONTROL_HZ)[0]
        base = position_range(self.clip_frames, *self.base_range_s, in_seconds=True, fps=CONTROL_HZ)
        return self.clip_frames - min(lo, base[0])

    def episode_scaling(self, env_id: str, seed: int) -> float:
        """The viewer-scaling factor of one episode (`scaling_range`): its env and seed alone
        decide it, so a resume or another seed range films each episode the same way."""
        rng = np.random.default_rng([seed, 17, list(ROAD_TYPES).index(env_id)])
        return scaling_factor(self.scaling_range, rng)

    def episodes(self) -> list[tuple[str, str, int]]:
        """Every episode, in collection order: (split, env id, seed)."""
        out = []
        for split in _SPLITS:
            first, count = getattr(self, f"{split}_seeds")
            out += [(split, e, s) for e in self.env_ids for s in range(first, first + count)]
        return out


def _episode_clips(config: StockCollectConfig, split: str, env_id: str, seed: int,
                   ep: StockEpisode, captioner: Captioner) -> tuple[list, int]:  # fmt: skip
    """The clips of one episode, collision clips first, as (record, first episode frame) pairs,
    and the number of collision cuts dropped (no room for them inside the episode)."""
    L, fps = config.clip_frames, float(CONTROL_HZ)
    road = ROAD_TYPES[env_id]
    base = f"{split}-{env_id}-s{seed}"
    rng = np.random.default_rng([seed, 11])
    cap_rng = np.random.default_rng([seed, 13])
    common = {"split": split, "num_frames": L, "fps": fps, "control_hz": fps, "source": SOURCE,
              "agent": f"idm-{config.driver}", "scenario": env_id, "seed": seed}  # fmt: skip
    h, w = ep.frames.shape[1:3]

    def record(clip_id: str, start: int, **fields) -> tuple[ClipRecord, int]:
        meta = {"episode_start_frame": start, "episode_frames": len(ep.frames),
                "frame_size": [int(h), int(w)], "simulation_hz": float(SIMULATION_HZ),
                "camera": ep.camera}  # fmt: skip
        rel = f"clips/{clip_id}{config.frame_format}"
        return ClipRecord(clip_id=clip_id, frames=rel, meta=meta, **common, **fields), start

    out, dropped = [], 0
    usable = len(ep.frames)
    if ep.crash is not None:
        cuts, dropped = collision_cuts(
            ep.crash, len(ep.frames), clip_frames=L, augment=config.augment, rng=rng,
            base_range=position_range(L, *config.base_range_s, in_seconds=True, fps=fps),
            aug_range=position_range(L, *config.aug_range, in_seconds=False, fps=fps),
        )  # fmt: skip
        infraction = {**ep.infraction, "scenario": env_id}
        caption = captioner.collision(infraction, ep.facts[max(0, ep.crash - L) : ep.crash + 1],
                                      road, cap_rng)  # fmt: skip
        for cut in cuts:
            suffix = "c0" if cut.index == 0 else f"c0a{cut.index}"
            out.append(record(f"{base}-{suffix}", cut.start, label="collision", caption=caption,
                              collision_frame=cut.position, augmented=cut.augmented,
                              parent_id=f"{base}-c0", infraction=infraction))  # fmt: skip
        usable = max(0, ep.crash - round(config.normal_margin_s * fps))
    for cut in normal_windows(usable, clip_frames=L, stride=config.normal_stride_frames,
                              limit=config.normal_clips_per_episode):  # fmt: skip
        caption = captioner.normal(ep.facts[cut.start : cut.start + L], road, cap_rng)
        out.append(record(f"{base}-n{cut.index}", cut.start, label="normal", caption=caption,
                          parent_id=f"{base}-n"))  # fmt: skip
    return out, dropped


def _film(config: StockCollectConfig, out: Path, written: frozenset,
          episode: tuple[str, str, int]) -> tuple[list, dict]:  # fmt: skip
    """Drive and film one episode, write its clips not in ``written``; (records, log entry)."""
    split, env_id, seed = episode
    ep = stock_episode(env_id, seed, config.max_frames, driver=config.driver,
                       post_crash_frames=config.post_crash_frames,
                       scaling=config.episode_scaling(env_id, seed))  # fmt: skip
    clips, dropped = _episode_clips(config, split, env_id, seed, ep, Captioner())
    for rec, start in clips:
        if rec.clip_id not in written:  # else written before an interruption
            clip = ep.frames[start : start + config.clip_frames]  # (L, H, W, 3)
            write_frames(clip, out / rec.frames, fps=float(CONTROL_HZ))
    entry = {"split": split, "env_id": env_id, "seed": seed, "frames": len(ep.frames),
             "crash": ep.crash, "cuts_dropped": dropped}  # fmt: skip
    return [rec for rec, _ in clips], entry


def collect_stock(config: StockCollectConfig, out_dir: str | os.PathLike, *, resume: bool = False,
                  progress: bool = True, workers: int = 1) -> dict:  # fmt: skip
    """Collect ``config`` into ``out_dir`` (layout in the module docstring); returns a summary
    (episodes run, clips written, crashes per split and env, collision cuts dropped at the
    episodes' start, seconds). ``workers`` processes film episodes side by side; the manifest
    and the log are written in collection order, so any ``workers`` gives the same bytes."""
    executor = LocalExecutor(workers)  # refuses a bad count before anything is touched
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path, log_path = out / "collect_config.json", out / "episodes.json"
    if resume and cfg_path.exists():
        recorded = StockCollectConfig.from_dict(json.loads(cfg_path.read_text()))
        if recorded != config:
            raise ValueError(
                f"--resume: {cfg_path} was written by a different config; resume with the same "
                "options or collect into a new folder"
            )
    writer = ManifestWriter(out / "manifest.jsonl", resume=resume)  # refuses a non-empty one first
    atomic_write_json(cfg_path, config.to_dict(), indent=2, sort_keys=True)
    done = json.loads(log_path.read_text()) if resume and log_path.exists() else []
    finished = {(d["split"], d["env_id"], d["seed"]) for d in done}
    todo = [e for e in config.episodes() if e not in finished]
    film = functools.partial(_film, config, out, writer.clip_ids)
    t0, written = time.perf_counter(), 0
    try:
        for i, (records, entry) in enumerate(executor(film, todo)):
            for rec in records:
                if rec.clip_id not in writer:
                    writer.append(rec)
                    written += 1
            done.append(entry)
            atomic_write_json(log_path, done, indent=1)
            if progress:
                print(f"\rcollect-stock {i + 1}/{len(todo)} episodes, {len(writer)} clips",
                      end="", file=sys.stderr, flush=True)  # fmt: skip
    finally:
        writer.close()
        if progress:
            print(file=sys.stderr)
    crashes: dict[str, dict[str, list[int]]] = {}
    for d in done:
        c = crashes.setdefault(d["split"], {}).setdefault(d["env_id"], [0, 0])
        c[0] += d["crash"] is not None
        c[1] += 1
    dropped = sum(d.get("cuts_dropped", 0) for d in done)
    write_stock_card(out, config, crashes, dropped)
    return {"episodes_run": len(todo), "clips_written": written, "clips_total": len(writer),
            "crashes": crashes, "cuts_dropped": dropped,
            "seconds": time.perf_counter() - t0}  # fmt: skip


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output folder (manifest.jsonl, clips/)")
    parser.add_argument("--env", nargs="+", default=list(ROAD_TYPES), choices=list(ROAD_TYPES),
                        help="stock envs to drive (default: all four)")  # fmt: skip
    defaults = StockCollectConfig()
    for split in _SPLITS:
        first, count = getattr(defaults, f"{split}_seeds")
        parser.add_argument(f"--{split}-seeds", type=int, nargs=2, default=[first, count],
                            metavar=("FIRST", "COUNT"),
                            help=f"{split} reset seeds per env (default {first} {count})")  # fmt: skip
    parser.add_argument("--scaling-range", type=float, nargs=2, metavar=("LO", "HI"),
                        default=list(defaults.scaling_range),
                        help="each episode's viewer scaling, as a multiple of the env's stock "
                        "value drawn log-uniformly from [LO, HI] (default 1 1: stock)")  # fmt: skip
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                        help="override any StockCollectConfig field, e.g. --set augment=3")  # fmt: skip
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes filming episodes side by side (default 1; same output)")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress line")


def config_from_args(args) -> StockCollectConfig:
    """The `StockCollectConfig` of parsed `vlaad collect-stock` flags (``--set`` last)."""
    d = {"env_ids": args.env, "train_seeds": args.train_seeds, "val_seeds": args.val_seeds,
         "test_seeds": args.test_seeds, "scaling_range": args.scaling_range,
         **parse_set(args.set)}  # fmt: skip
    return StockCollectConfig.from_dict({**StockCollectConfig().to_dict(), **d})


def run(args) -> int:
    summary = collect_stock(config_from_args(args), args.out, resume=args.resume,
                            progress=not args.no_progress, workers=args.workers)  # fmt: skip
    crashes = "; ".join(f"{split}: " + ", ".join(f"{e} {c}/{n}" for e, (c, n) in envs.items())
                        for split, envs in summary["crashes"].items())  # fmt: skip
    print(f"collected {summary['clips_written']} new clips ({summary['clips_total']} in total) "
          f"from {summary['episodes_run']} episodes in {summary['seconds']:.1f} s; crashes "
          f"{crashes}; {summary['cuts_dropped']} collision cuts dropped (a crash too early for "
          f"them); manifest {args.out}/manifest.jsonl")  # fmt: skip
    return 0
