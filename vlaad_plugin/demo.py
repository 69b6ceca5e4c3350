"""`vlaad demo`: the main job — the paper's closed-loop comparison, end to end, in highway-env.

```
vlaad demo [--preset smoke|quick|full|token] [--out DIR] [--policy tfpp|sb3|lerobot] [--workers N]
```

``--policy sb3`` / ``--policy lerobot``: the same stages and table for a Stable-Baselines3 PPO
(`vlaad_plugin.closedloop.other_policies`) or LeRobot's ACT (`vlaad_plugin.closedloop.lerobot_policy`);
their run directories default to ``runs/demo-<preset>-sb3`` / ``runs/demo-<preset>-lerobot``.

Stages (each cached in the run directory; a re-run skips the finished ones, ``--redo STAGE``
re-runs one stage and everything after it):

1. ``collect``: the highway-Collide clip dataset (``vlaad_plugin.collect``, the preset's size).
2. ``scorers``: the offline default backbone trained on the training split, then frozen, with a
   VLAAD-MIL head and a clip-level VLAAD head (``vlaad_plugin.training.train_scorer``).
3. ``demos``: expert demonstrations on the *training* scenario configurations
   (hindsight labels, `vlaad_plugin.closedloop.demos`).
4. ``pretrain``: the TF++-style policy by behaviour cloning -> the pretrained checkpoint.
5. ``finetune_data``: the fine-tuning set, shared by the three fine-tuned rows: fresh expert
   demonstrations + DAgger states driven by the pretrained policy and labelled by the expert's
   plan (``imitation.collect_policy_states``).
6. ``finetune``: 5 epochs at lr 1e-4 from the pretrained checkpoint — without the token, with the
   VLAAD token, with the VLAAD-MIL token (``imitation.finetune``; same data, epochs and lr).
7. ``evaluate``: the four rows on held-out routes (the validation split's scenario
   configurations) x evaluation seeds, closed loop at 20 Hz with a 4 Hz risk token
   (`vlaad_plugin.closedloop.rollout`).
8. ``report``: ``results.md``, ``results.json``, plots (DS per route; risk traces of the MIL and
   non-MIL tokens on an evaluation episode with its collision marked) and a GIF of that episode.

``--preset token`` is the short RiskToken demo (untrained tiny scorer on highway-env, no training).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write_json, atomic_write_text
from vlaad_plugin.closedloop.routes import interleave_scenarios

__all__ = [
    "DemoPreset",
    "PRESETS",
    "STAGES",
    "ROWS",
    "add_arguments",
    "run",
    "run_pipeline",
    "token_demo",
]

STAGES = (
    "collect",
    "scorers",
    "demos",
    "pretrain",
    "finetune_data",
    "finetune",
    "evaluate",
    "report",
)
ROWS = ("baseline", "finetune_no_token", "finetune_vlaad", "finetune_vlaad_mil")
# Preset fields that only change the evaluation: a run directory can be re-evaluated with them.
_EVALUATION_FIELDS = ("n_routes", "n_seeds", "route_seconds", "workers")
_DEMO_SEED_BASE = 8_000_000  # policy demonstrations (disjoint from collect and route seeds)
_FINETUNE_SEED_BASE = 8_500_000
_PIPELINE_POLICIES = ("tfpp", "sb3", "lerobot")  # --policy values with a closed-loop pipeline


@dataclass(frozen=True)
class DemoPreset:
    """Sizes of one pipeline preset.

    Attributes:
        name: preset name.
        collect: ``vlaad_plugin.collect`` preset name; ``collect_overrides`` change its fields.
        collect_overrides: ``CollectConfig`` fields to change (as ``(name, value)`` pairs).
        scorer: ``"embedded"`` (the offline default backbone) or ``"tiny"`` (tests).
        backbone_steps: backbone training budget in optimiser steps.
        head_epochs: head-training epochs.
        policy: ``"small"`` (128 px TF++-style policy sized for a 2-core CPU), ``"default"``
            or ``"tiny"``.
        demo_episodes: expert episodes per training configuration for pre-training.
        demo_seconds: length of each demonstration episode.
        pretrain_epochs: behaviour-cloning epochs of the pretrained checkpoint.
        finetune_demo_episodes: fresh expert episodes (over the training configurations) in the
            fine-tuning set.
        dagger_episodes: pretrained-policy episodes (expert-labelled) in the fine-tuning set.
        dagger_seconds: length of each DAgger episode.
        finetune_epochs: 5 (the paper); the same for the three fine-tuned rows.
        finetune_lr: 1e-4 (the paper).
        n_routes: evaluation routes (the paper: 20).
        n_seeds: evaluation seeds per route (the paper: 3).
        route_seconds: time budget of a route (None: the scenario's episode length).
        workers: default worker processes.
    """

    name: str
    collect: str
    collect_overrides: tuple[tuple[str, Any], ...] = ()
    scorer: str = "embedded"
    backbone_steps: int = 150
    head_epochs: int = 50
    policy: str = "small"
    demo_episodes: int = 1
    demo_seconds: float = 12.0
    pretrain_epochs: int = 10
    finetune_demo_episodes: int = 5
    dagger_episodes: int = 5
    dagger_seconds: float = 6.0
    finetune_epochs: int = 5
    finetune_lr: float = 1e-4
    n_routes: int = 10
    n_seeds: int = 1
    route_seconds: float | None = 12.0
    workers: int = 2
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.scorer not in ("embedded", "tiny"):
            raise ValueError(
                f"DemoPreset.scorer: expected 'embedded' or 'tiny', got {self.scorer!r}"
            )
        if self.policy not in ("small", "default", "tiny"):
            raise ValueError(
                f"DemoPreset.policy: expected 'small', 'default' or 'tiny', got {self.policy!r}"
            )
        for name in (
            "head_epochs",
            "demo_episodes",
            "pretrain_epochs",
            "finetune_epochs",
            "n_routes",
            "n_seeds",
            "workers",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"DemoPreset.{name}: expected an int >= 1, got {v!r}")
        for name in ("backbone_steps", "finetune_demo_episodes", "dagger_episodes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"DemoPreset.{name}: expected an int >= 0, got {v!r}")
        if self.finetune_demo_episodes + self.dagger_episodes < 1:
            raise ValueError("DemoPreset: the fine-tuning set needs at least one episode, got 0")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["collect_overrides"] = dict(self.collect_overrides)
        return d


PRESETS: dict[str, DemoPreset] = {
    # Tests / CI: the collection's smoke preset, tiny models, two 3-second routes; fine-tuning
    # still runs its 5 epochs.
    "smoke": DemoPreset(
        name="smoke",
        collect="smoke",
        scorer="tiny",
        backbone_steps=2,
        head_epochs=2,
        policy="tiny",
        demo_episodes=1,
        demo_seconds=3.0,
        pretrain_epochs=1,
        finetune_demo_episodes=1,
        dagger_episodes=1,
        dagger_seconds=1.0,
        n_routes=2,
        n_seeds=1,
        route_seconds=3.0,
        workers=1,
    ),
    # The README's run: the paper's 20 routes x 3 seeds with small models; ~10 minutes on 2 idle
    # CPU cores (measured), within ~20 minutes on a busy one.
    "quick": DemoPreset(
        name="quick",
        collect="quick",
        backbone_steps=60,
        head_epochs=50,
        policy="small",
        demo_episodes=1,
        demo_seconds=12.0,
        pretrain_epochs=20,
        finetune_demo_episodes=5,
        dagger_episodes=5,
        dagger_seconds=6.0,
        n_routes=20,
        n_seeds=3,
        route_seconds=12.0,
        workers=2,
    ),
    # Paper scale: the full collection, full-length routes (20 x 3), the default policy.
    "full": DemoPreset(
        name="full",
        collect="full",
        backbone_steps=2000,
        head_epochs=50,
        policy="default",
        demo_episodes=10,
        demo_seconds=30.0,
        pretrain_epochs=30,
        finetune_demo_episodes=50,
        dagger_episodes=50,
        dagger_seconds=20.0,
        n_routes=20,
        n_seeds=3,
        route_seconds=None,
        workers=8,
    ),
}


# ------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        default="quick",
        choices=[*PRESETS, "token"],
        help="pipeline size (default quick, ~20 min on 2 cores); token: the short RiskToken demo",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run directory (default runs/demo-<preset>)"
    )
    parser.add_argument(
        "--policy",
        default="tfpp",
        choices=["tfpp", "sb3", "lerobot"],
        help="the driving policy the token is plugged into (default tfpp)",
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: preset's)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of the main process (default 1)",
    )
    parser.add_argument(
        "--manifest",
        type=Path,
        default=None,
        help="use this clip manifest instead of collecting one",
    )
    parser.add_argument(
        "--redo", choices=STAGES, default=None, help="re-run this stage and every later one"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--seconds", type=float, default=8.0, help="token preset: seconds to drive")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pipeline / token preset")
    try:
        from vlaad_plugin.distributed.ray_executor import add_executor_arguments
    except ImportError:  # the scale-out package is optional
        return
    add_executor_arguments(parser)  # --executor process|ray, --ray-address, --max-retries


def run(args: argparse.Namespace) -> int:
    if args.preset == "token":
        return _run_token(args)
    suffix = "" if args.policy == "tfpp" else f"-{args.policy}"
    out = args.out or Path("runs") / f"demo-{args.preset}{suffix}"
    executor = None
    if getattr(args, "executor", "process") != "process" or getattr(args, "ray_address", None):
        from vlaad_plugin.distributed.ray_executor import executor_from_args

        executor = executor_from_args(args, workers=args.workers)
    try:
        run_pipeline(
            PRESETS[args.preset],
            out,
            workers=args.workers,
            threads=args.threads,
            manifest=args.manifest,
            redo=args.redo,
            progress=not args.quiet,
            seed=args.seed,
            executor=executor,
            **({} if args.policy == "tfpp" else {"policy": args.policy}),
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad demo: error: {err}", file=sys.stderr)
        return 2
    print((Path(out) / "results.md").read_text())
    print(f"run directory: {Path(out).resolve()}")
    return 0


# ------------------------------------------------------------------------------------ pipeline
class _Run:
    """The run directory: stage bookkeeping (``stages.json``) and paths."""

    def __init__(self, root: Path, preset: DemoPreset, redo: str | None, log) -> None:
        self.root = root
        self.log = log
        root.mkdir(parents=True, exist_ok=True)
        self.state_path = root / "stages.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.is_file() else {}
        previous = self.state.get("_preset")
        current = json.loads(json.dumps(preset.to_dict()))  # tuples -> lists, as stored
        if previous is not None and previous != current:
            changed = sorted(
                k for k in set(previous) | set(current) if previous.get(k) != current.get(k)
            )
            if set(changed) - set(_EVALUATION_FIELDS):
                raise ValueError(
                    f"{root} holds a run of another preset configuration "
                    f"({previous.get('name')!r}; fields {changed} differ); use another --out or "
                    "delete it"
                )
            log(f"evaluation settings changed ({changed}): re-running evaluate and report")
            for s in ("evaluate", "report"):
                self.state.pop(s, None)
        self.state["_preset"] = current
        if redo is not None:
            for s in STAGES[STAGES.index(redo) :]:
                self.state.pop(s, None)
        self._save()

    def _save(self) -> None:
        atomic_write_json(self.state_path, self.state, indent=2)

    def done(self, stage: str) -> bool:
        return stage in self.state

    def info(self, stage: str) -> dict[str, Any]:
        return self.state[stage].get("info", {})

    def stage(self, stage: str, fn) -> dict[str, Any]:
        if self.done(stage):
            self.log(f"[{stage}] cached ({self.state[stage]['seconds']:.1f} s when run)")
            return self.info(stage)
        self.log(f"[{stage}] running")
        t0, c0 = time.perf_counter(), time.process_time()
        info = fn() or {}
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        self.state[stage] = {"seconds": seconds, "main_process_cpu_seconds": cpu, "info": info}
        self._save()
        self.log(f"[{stage}] done in {seconds:.1f} s (main-process CPU {cpu:.1f} s)")
        return info

    def seconds(self) -> dict[str, float]:
        return {s: float(self.state[s]["seconds"]) for s in STAGES if s in self.state}


def _scorer_config(preset: DemoPreset):
    from vlaad_plugin.config import ScorerConfig

    if preset.scorer == "tiny":
        return ScorerConfig.tiny(text_encoder="minilm")
    return ScorerConfig.embedded()


def _policy_config(preset: DemoPreset, frame_size: int):
    from vlaad_plugin.policies.tfpp import TFPPConfig

    # use_target_point: the route's target point 20 m ahead (closedloop.demos.route_target_point)
    # sets the GRU's h0, as TF++'s target point; highway-env frames are world-aligned, so the
    # route's direction is hard to read from pixels alone.
    if preset.policy == "tiny":
        return TFPPConfig.tiny(image_size=frame_size, use_target_point=True)
    if preset.policy == "small":
        return TFPPConfig.default(
            image_size=frame_size,
            use_target_point=True,
            encoder_channels=(16, 32, 48, 64),
            d_model=64,
            num_heads=4,
            num_layers=2,
            dim_feedforward=128,
        )
    return TFPPConfig.default(image_size=frame_size, use_target_point=True)


def _configs(records, split: str) -> list[str]:
    return sorted({str(r.scenario) for r in records if r.split == split and r.scenario})


def _parse(config_name: str) -> tuple[str, int]:
    scenario, _, v = config_name.rpartition("/v")
    return scenario, int(v)


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in (
        "vlaad-plugin",
        "torch",
        "transformers",
        "numpy",
        "gymnasium",
        "highway-env",
        "scipy",
        "stable-baselines3",
        "lerobot",
    ):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    out["cpus"] = str(os.cpu_count())
    return out


def _executor(workers: int):
    from vlaad_plugin.collect.runner import LocalExecutor

    return LocalExecutor(workers)


def run_pipeline(
    preset: DemoPreset,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    threads: int | None = None,
    manifest: str | os.PathLike | None = None,
    redo: str | None = None,
    progress: bool = True,
    seed: int = 0,
    executor: Any = None,
    log=print,
    policy: str = "tfpp",
) -> Path:
    """Run (or resume) the whole pipeline into ``out_dir``; returns the run directory.

    Args:
        preset: the sizes (`PRESETS`).
        out_dir: the run directory (stages already finished there are skipped).
        workers: local worker processes (default: the preset's).
        threads: torch threads of this process (default 1).
        manifest: an existing clip manifest instead of the collect stage.
        redo: re-run this stage and all later ones.
        progress: tqdm bars and per-epoch lines.
        seed: seed of collection, training and the policy data.
        executor: any ``executor(fn, items)`` (e.g. ``vlaad_plugin.distributed.RayExecutor``)
            for collection, demonstrations and closed-loop episodes; default: local processes.
        log: where stage lines go.
        policy: ``"tfpp"`` (the TF++-style policy), ``"sb3"`` (a Stable-Baselines3 PPO,
            `vlaad_plugin.closedloop.other_policies`) or ``"lerobot"`` (LeRobot's ACT,
            `vlaad_plugin.closedloop.lerobot_policy`): the policy of the demos .. report stages.
    """
    import torch

    t_start = time.perf_counter()
    if threads is None:
        # One thread unless asked: the worker processes already use the cores, and on a busy
        # 2-core machine 2 torch threads made an epoch 10x slower (measured: 42 s vs 4 s).
        threads = 1
    torch.set_num_threads(max(1, int(threads)))
    workers = int(workers or preset.workers)
    if workers < 1:
        raise ValueError(f"workers: expected an int >= 1, got {workers}")
    root = Path(out_dir)
    if policy not in _PIPELINE_POLICIES:
        raise ValueError(f"policy: expected one of {_PIPELINE_POLICIES}, got {policy!r}")
    r = _Run(root, preset, redo, log)
    if policy != "tfpp" or "_policy" in r.state:
        previous = r.state.get("_policy", "tfpp")
        if previous != policy and any(r.done(s) for s in STAGES[STAGES.index("demos") :]):
            raise ValueError(
                f"{root} holds policy stages of --policy {previous}; use another --out, or "
                f"--redo demos to redo the policy stages with --policy {policy}"
            )
        r.state["_policy"] = policy
        r._save()
    external = executor
    executor = external if external is not None else _executor(workers)

    # 1. collect ---------------------------------------------------------------------------
    def collect_stage():
        if manifest is not None:
            path = Path(manifest).resolve()
            if not path.is_file():
                raise FileNotFoundError(f"--manifest {path}: no such file")
            return {"manifest": str(path), "collected": False}
        from vlaad_plugin.collect import collect
        from vlaad_plugin.collect import preset as collect_preset

        cfg = collect_preset(preset.collect).replace(seed=seed, **dict(preset.collect_overrides))
        summary = collect(
            cfg, root / "data", resume=True, workers=workers, executor=external, progress=progress
        )
        return {
            "manifest": str((root / "data" / "manifest.jsonl").resolve()),
            "collected": True,
            "clips": summary.clips_total,
            "collect_config": cfg.to_dict(),
        }

    cinfo = r.stage("collect", collect_stage)
    manifest_path = Path(cinfo["manifest"])
    from vlaad_plugin.data.manifest import read_manifest

    records = read_manifest(manifest_path)
    train_configs = _configs(records, "train")
    held_out = _configs(records, "val") or _configs(records, "test")
    if not train_configs or not held_out:
        raise ValueError(
            f"{manifest_path}: expected clips with scenario configurations in both the train and "
            f"the val split (scenario-based splits), got train {train_configs}, val {held_out}"
        )
    # The fine-tuning sets draw their episodes from the front of this order: every scenario first.
    mixed = interleave_scenarios(train_configs)
    frame_size = int(cinfo.get("collect_config", {}).get("frame_size", 0))
    if not frame_size:
        from vlaad_plugin.data.video import load_clip

        frame_size = int(load_clip(records[0], manifest_path.parent).shape[1])

    # 2. scorers ---------------------------------------------------------------------------
    scorer_dirs = {"vlaad_mil": root / "scorers" / "vlaad_mil", "vlaad": root / "scorers" / "vlaad"}

    def scorers_stage():
        from vlaad_plugin.training.trainer import BackboneTrainConfig, train_scorer

        common = dict(
            epochs=preset.head_epochs,
            seed=seed,
            n_seeds=1,
            plots=preset.name != "smoke",
            progress=progress,
            cache_dir=root / "cache",
        )
        train_scorer(
            manifest_path,
            scorer_dirs["vlaad_mil"],
            mil=True,
            variants=("full",),
            scorer_config=_scorer_config(preset),
            backbone_config=BackboneTrainConfig(steps=preset.backbone_steps),
            **common,
        )
        train_scorer(
            manifest_path,
            scorer_dirs["vlaad"],
            mil=False,
            variants=("no_mil",),
            backbone=scorer_dirs["vlaad_mil"] / "backbone",
            **common,
        )
        out = {}
        for name, d in scorer_dirs.items():
            m = (
                json.loads((d / "metrics.json").read_text())
                if (d / "metrics.json").is_file()
                else {}
            )
            out[name] = {k: m.get(k) for k in ("auc", "f1", "accuracy", "threshold", "split")}
        return {"open_loop": out}

    sinfo = r.stage("scorers", scorers_stage)
    if policy != "tfpp":
        return _run_other_policy(
            policy,
            r,
            preset,
            root,
            train_configs=train_configs,
            held_out=held_out,
            frame_size=frame_size,
            scorer_dirs=scorer_dirs,
            sinfo=sinfo,
            manifest_path=manifest_path,
            workers=workers,
            executor=executor,
            progress=progress,
            seed=seed,
            log=log,
            t_start=t_start,
        )
    pcfg = _policy_config(preset, frame_size)

    # 3. demos -----------------------------------------------------------------------------
    data_dir = root / "policy_data"

    def demo_tasks(configs, episodes, seconds, base):
        from vlaad_plugin.closedloop.demos import DemoTask

        tasks = []
        for e in range(episodes):
            for k, c in enumerate(configs):
                scenario, variant = _parse(c)
                tasks.append(
                    DemoTask(
                        scenario,
                        variant,
                        base + 1000 * seed + 100 * e + k,
                        duration_s=seconds,
                        num_waypoints=pcfg.num_waypoints,
                        frame_size=frame_size,
                    )
                )
        return tasks

    def demos_stage():
        from vlaad_plugin.closedloop.demos import hindsight_demonstrations

        tasks = demo_tasks(
            train_configs, preset.demo_episodes, preset.demo_seconds, _DEMO_SEED_BASE
        )
        data, info = hindsight_demonstrations(tasks, executor=executor, progress=progress)
        data.save(data_dir / "demos.safetensors")
        return info

    r.stage("demos", demos_stage)

    # 4. pretrain --------------------------------------------------------------------------
    policy_dirs = {row: root / "policies" / row for row in ROWS}
    policy_dirs["baseline"] = root / "policies" / "pretrained"

    def pretrain_stage():
        from vlaad_plugin.imitation import DrivingDataset, TrainConfig, pretrain

        data = DrivingDataset.load(data_dir / "demos.safetensors")
        policy, result = pretrain(
            data,
            pcfg,
            epochs=preset.pretrain_epochs,
            config=TrainConfig(seed=seed),
            seed=seed,
            log=log if progress else None,
        )
        policy.save_pretrained(policy_dirs["baseline"])
        return {"rows": len(data), "history": result.history, "steps": result.steps}

    r.stage("pretrain", pretrain_stage)

    # 5. fine-tuning data --------------------------------------------------------------------
    def finetune_data_stage():
        from vlaad_plugin.closedloop.demos import hindsight_demonstrations
        from vlaad_plugin.imitation import DrivingDataset

        parts, info = [], {}
        if preset.finetune_demo_episodes:
            configs = [mixed[e % len(mixed)] for e in range(preset.finetune_demo_episodes)]
            tasks = []
            for e, c in enumerate(configs):
                scenario, variant = _parse(c)
                from vlaad_plugin.closedloop.demos import DemoTask

                tasks.append(
                    DemoTask(
                        scenario,
                        variant,
                        _FINETUNE_SEED_BASE + 1000 * seed + e,
                        duration_s=preset.demo_seconds,
                        num_waypoints=pcfg.num_waypoints,
                        frame_size=frame_size,
                    )
                )
            demos, dinfo = hindsight_demonstrations(tasks, executor=executor, progress=progress)
            parts.append(demos)
            info["expert"] = dinfo
        if preset.dagger_episodes:
            from vlaad_plugin.closedloop.demos import DaggerTask, DemoTask, hindsight_demonstrations

            dagger_tasks = []
            for e in range(preset.dagger_episodes):
                scenario, variant = _parse(mixed[e % len(mixed)])
                demo_task = DemoTask(
                    scenario,
                    variant,
                    _FINETUNE_SEED_BASE + 500 + 1000 * seed + e,
                    duration_s=preset.dagger_seconds,
                    num_waypoints=pcfg.num_waypoints,
                    frame_size=frame_size,
                )
                dagger_tasks.append(DaggerTask(str(policy_dirs["baseline"].resolve()), demo_task))
            states, dinfo = hindsight_demonstrations(
                dagger_tasks, executor=executor, progress=progress
            )
            parts.append(states)
            info["dagger"] = dinfo
        data = DrivingDataset.concat(parts)
        data.save(data_dir / "finetune.safetensors")
        info["rows"] = len(data)
        info["policy_rows"] = int((data["source"] == 1).sum())
        return info

    finfo = r.stage("finetune_data", finetune_data_stage)

    # 6. fine-tune the three rows ----------------------------------------------------------------
    def finetune_stage():
        from vlaad_plugin import RiskToken
        from vlaad_plugin.imitation import DrivingDataset, finetune
        from vlaad_plugin.policies.tfpp import TFPPStylePolicy
        from vlaad_plugin.scorer import VLAADScorer

        data = DrivingDataset.load(data_dir / "finetune.safetensors")
        pretrained = TFPPStylePolicy.from_pretrained(policy_dirs["baseline"])
        out = {}
        for row, scorer in (
            ("finetune_no_token", None),
            ("finetune_vlaad", "vlaad"),
            ("finetune_vlaad_mil", "vlaad_mil"),
        ):
            token = None
            if scorer is not None:
                # Rows are stored at 4 Hz: one token step per row (frame_stride 1).
                token = RiskToken(VLAADScorer.from_pretrained(scorer_dirs[scorer]), frame_stride=1)
            t0 = time.perf_counter()
            policy, result = finetune(
                pretrained,
                data,
                epochs=preset.finetune_epochs,
                lr=preset.finetune_lr,
                token=token,
                log=log if progress else None,
            )
            policy.save_pretrained(policy_dirs[row])
            out[row] = {
                "epochs": result.epochs,
                "steps": result.steps,
                "expected_steps": result.expected_steps,
                "final_loss": result.history[-1]["loss"],
                "seconds": time.perf_counter() - t0,
            }
        return out

    r.stage("finetune", finetune_stage)

    # 7. evaluate ------------------------------------------------------------------------------
    from vlaad_plugin.closedloop.rollout import RolloutConfig, TFPPAgentFactory
    from vlaad_plugin.closedloop.routes import make_routes

    routes = make_routes(held_out, preset.n_routes, duration_s=preset.route_seconds)
    seeds = list(range(preset.n_seeds))
    rollout_cfg = RolloutConfig(frame_size=frame_size)
    factories = {
        "baseline": TFPPAgentFactory(str(policy_dirs["baseline"].resolve())),
        "finetune_no_token": TFPPAgentFactory(str(policy_dirs["finetune_no_token"].resolve())),
        "finetune_vlaad": TFPPAgentFactory(
            str(policy_dirs["finetune_vlaad"].resolve()), str(scorer_dirs["vlaad"].resolve())
        ),
        "finetune_vlaad_mil": TFPPAgentFactory(
            str(policy_dirs["finetune_vlaad_mil"].resolve()),
            str(scorer_dirs["vlaad_mil"].resolve()),
        ),
    }
    eval_path = root / "eval" / "records.json"

    def evaluate_stage():
        from vlaad_plugin.closedloop.rollout import evaluate

        rows = evaluate(factories, routes, seeds, rollout_cfg, executor=executor, progress=progress)
        eval_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(eval_path, rows)
        return {"episodes": sum(len(v) for v in rows.values())}

    r.stage("evaluate", evaluate_stage)

    # 8. report --------------------------------------------------------------------------------
    def report_stage():
        return _report(
            root,
            preset,
            json.loads(eval_path.read_text()),
            routes,
            seeds,
            rollout_cfg,
            factories,
            scorer_dirs,
            {
                "manifest": str(manifest_path),
                "train_configs": train_configs,
                "held_out_configs": held_out,
                "frame_size": frame_size,
                "policy_config": pcfg.to_dict(),
                "open_loop": sinfo.get("open_loop"),
                "finetune_data": finfo,
                "workers": workers,
                "seed": seed,
            },
            r,
            t_start,
        )

    r.stage("report", report_stage)
    # Stage timings include the report itself: rewrite the timing part of results.md/json.
    _finalise_timings(root, r)
    return root


def _collision_episode(rows: dict[str, list[dict]]) -> tuple[str, dict] | None:
    for row in ("baseline", "finetune_no_token", "finetune_vlaad", "finetune_vlaad_mil"):
        for rec in rows.get(row, []):
            if any(i["type"] != "stuck" for i in rec["infractions"]):
                return row, rec
    return None


def _run_other_policy(
    policy,
    r,
    preset,
    root,
    *,
    train_configs,
    held_out,
    frame_size,
    scorer_dirs,
    sinfo,
    manifest_path,
    workers,
    executor,
    progress,
    seed,
    log,
    t_start,
) -> Path:
    """Stages demos .. report for ``--policy sb3`` (`closedloop.other_policies`) and ``--policy
    lerobot`` (`closedloop.lerobot_policy`)."""
    policy_dirs = {row: root / f"policies-{policy}" / row for row in ROWS}
    policy_dirs["baseline"] = root / f"policies-{policy}" / "pretrained"
    data_dir = root / f"policy_data-{policy}"
    stages = _sb3_stages if policy == "sb3" else _lerobot_stages
    factory, control_hz, policy_config, notes = stages(
        r,
        preset,
        policy_dirs,
        data_dir,
        train_configs=train_configs,
        frame_size=frame_size,
        scorer_dirs=scorer_dirs,
        executor=executor,
        progress=progress,
        seed=seed,
        log=log,
    )
    from vlaad_plugin.closedloop.rollout import RolloutConfig
    from vlaad_plugin.closedloop.routes import make_routes

    routes = make_routes(held_out, preset.n_routes, duration_s=preset.route_seconds)
    seeds = list(range(preset.n_seeds))
    rollout_cfg = RolloutConfig(frame_size=frame_size, control_hz=control_hz)
    factories = {
        row: factory(
            str(policy_dirs[row].resolve()),
            None if scorer is None else str(scorer_dirs[scorer].resolve()),
        )
        for row, scorer in (
            ("baseline", None),
            ("finetune_no_token", None),
            ("finetune_vlaad", "vlaad"),
            ("finetune_vlaad_mil", "vlaad_mil"),
        )
    }
    eval_path = root / "eval" / "records.json"

    def evaluate_stage():
        from vlaad_plugin.closedloop.rollout import evaluate

        rows = evaluate(factories, routes, seeds, rollout_cfg, executor=executor, progress=progress)
        eval_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(eval_path, rows)
        return {"episodes": sum(len(v) for v in rows.values())}

    r.stage("evaluate", evaluate_stage)
    notes = [
        f"{len(routes)} routes x {len(seeds)} seed(s): routes are (held-out scenario configuration, "
        f"seed) pairs over {held_out} (the collected dataset's val split).",
        *notes,
        f"Fine-tuning: {preset.finetune_epochs} epochs at lr {preset.finetune_lr:g} for each row.",
    ]

    def report_stage():
        return _report(
            root,
            preset,
            json.loads(eval_path.read_text()),
            routes,
            seeds,
            rollout_cfg,
            factories,
            scorer_dirs,
            {
                "manifest": str(manifest_path),
                "train_configs": train_configs,
                "held_out_configs": held_out,
                "frame_size": frame_size,
                "policy_config": {"policy": policy, **policy_config},
                "open_loop": sinfo.get("open_loop"),
                "finetune_data": r.info("finetune_data"),
                "workers": workers,
                "seed": seed,
            },
            r,
            t_start,
            policy=policy,
            notes=notes,
        )

    r.stage("report", report_stage)
    _finalise_timings(root, r)
    return root


def _finetune_set_sizes(preset, frame_size, seed) -> dict[str, Any]:
    """The fine-tuning set's sizes and seeds, shared by the SB3 and LeRobot stages."""
    return {
        "expert_episodes": preset.finetune_demo_episodes,
        "expert_seconds": preset.demo_seconds,
        "dagger_episodes": preset.dagger_episodes,
        "dagger_seconds": preset.dagger_seconds,
        "frame_size": frame_size,
        "seed": seed,
        "seed_base": _FINETUNE_SEED_BASE,
    }


def _sb3_stages(
    r, preset, policy_dirs, data_dir, *, train_configs, frame_size, scorer_dirs, seed, **_
):
    """demos .. finetune for a Stable-Baselines3 PPO; returns (factory, control Hz, policy
    config, notes)."""
    from vlaad_plugin.closedloop import other_policies as op

    data_path = data_dir / "finetune.safetensors"
    pretrain_epochs = op.PRETRAIN_EPOCH_FACTOR * preset.pretrain_epochs
    r.stage(
        "demos",
        lambda: {
            "note": "expert demonstrations are collected inside the pretrain stage "
            "(finetune_sb3.collect_relabelled, beta 1: the expert drives)",
            "episodes": preset.demo_episodes * len(train_configs),
            "seconds": preset.demo_seconds,
        },
    )
    r.stage(
        "pretrain",
        lambda: op.sb3_pretrain(
            train_configs,
            policy_dirs["baseline"],
            episodes=preset.demo_episodes,
            seconds=preset.demo_seconds,
            epochs=preset.pretrain_epochs,
            frame_size=frame_size,
            seed=seed,
            seed_base=_DEMO_SEED_BASE,
        ),
    )
    finfo = r.stage(
        "finetune_data",
        lambda: op.sb3_finetune_data(
            policy_dirs["baseline"],
            interleave_scenarios(train_configs),
            data_path,
            **_finetune_set_sizes(preset, frame_size, seed),
        ),
    )
    r.stage(
        "finetune",
        lambda: op.sb3_finetune_rows(
            policy_dirs["baseline"],
            data_path,
            policy_dirs,
            scorer_dirs,
            epochs=preset.finetune_epochs,
            lr=preset.finetune_lr,
            seed=seed,
        ),
    )
    notes = [
        "Policy: Stable-Baselines3 PPO (MlpPolicy 64-64, highway-env Kinematics observation, "
        f"20 Hz), behaviour-cloned ({pretrain_epochs} epochs at lr {op.PRETRAIN_LR:g}) on the "
        "privileged expert's demonstrations on the train-split configurations.",
        f"Fine-tuning set shared by the three fine-tuned rows: {finfo.get('rows')} expert-labelled "
        f"states ({finfo.get('policy_rows')} visited by the pretrained policy half of the time, "
        "DAgger beta 0.5); token rows: adapters.sb3.inject_risk, risk of each token on the same "
        "states (4 Hz frames).",
    ]
    config = {
        "algorithm": "PPO",
        "net_arch": [64, 64],
        "observation": "Kinematics",
        "control_hz": op.CONTROL_HZ,
        "pretrain_epochs": pretrain_epochs,
        "pretrain_lr": op.PRETRAIN_LR,
    }
    return op.SB3AgentFactory, op.CONTROL_HZ, config, notes


def _lerobot_stages(
    r,
    preset,
    policy_dirs,
    data_dir,
    *,
    train_configs,
    frame_size,
    scorer_dirs,
    executor,
    progress,
    seed,
    log,
):
    """demos .. finetune for LeRobot's ACT; returns (factory, control Hz, policy config, notes)."""
    from vlaad_plugin.closedloop import lerobot_policy as lp

    demos_root = data_dir / "demos"
    roots = {name: data_dir / f"finetune_{name}" for name in ("vlaad", "vlaad_mil")}
    epoch_log = log if progress else None
    dinfo = r.stage(
        "demos",
        lambda: lp.act_demos(
            train_configs,
            demos_root,
            episodes=preset.demo_episodes,
            seconds=preset.demo_seconds,
            frame_size=frame_size,
            seed=seed,
            seed_base=_DEMO_SEED_BASE,
            executor=executor,
            progress=progress,
        ),
    )
    pinfo = r.stage(
        "pretrain",
        lambda: lp.act_pretrain(
            demos_root,
            policy_dirs["baseline"],
            epochs=preset.pretrain_epochs,
            seed=seed,
            tiny=preset.policy == "tiny",
            log=epoch_log,
        ),
    )
    finfo = r.stage(
        "finetune_data",
        lambda: lp.act_finetune_data(
            policy_dirs["baseline"],
            interleave_scenarios(train_configs),
            roots,
            scorer_dirs,
            **_finetune_set_sizes(preset, frame_size, seed),
            executor=executor,
            progress=progress,
        ),
    )
    r.stage(
        "finetune",
        lambda: lp.act_finetune_rows(
            policy_dirs["baseline"],
            roots,
            policy_dirs,
            epochs=preset.finetune_epochs,
            lr=preset.finetune_lr,
            seed=seed,
            log=epoch_log,
        ),
    )
    from lerobot.policies.act.configuration_act import ACTConfig

    side = min(frame_size, lp.MAX_IMAGE)
    act = lp.act_config(side, tiny=preset.policy == "tiny")
    notes = [
        f"Policy: LeRobot ACTPolicy (dim {act.dim_model}, ResNet-18 from scratch, {side} px image "
        f"+ state {list(lp.STATE_NAMES)}), queried at 4 Hz for chunks of {lp.CHUNK_SIZE} actions "
        f"at 20 Hz ({lp.FRAME_STRIDE} executed); behaviour-cloned {pinfo.get('epochs')} epochs at "
        f"lr {lp.PRETRAIN_LR:g} on {dinfo.get('query_states')} query states of the privileged "
        "expert's demonstrations on the train-split configurations.",
        f"Fine-tuning set shared by the three fine-tuned rows: {finfo.get('query_states')} "
        f"expert-labelled query states ({finfo.get('episodes')} episodes; "
        f"{finfo.get('policy_ticks')} of {finfo.get('ticks')} ticks driven by the pretrained "
        "policy, DAgger beta 0.5 per 4 Hz chunk); token rows: adapters.lerobot.inject_risk, each "
        "token's causal risk on the same states as the last observation.state entry.",
    ]
    config = {
        "class": f"{ACTConfig.__module__}.ACTConfig",
        "act": {
            k: getattr(act, k)
            for k in (
                "chunk_size",
                "n_action_steps",
                "dim_model",
                "n_heads",
                "dim_feedforward",
                "n_encoder_layers",
                "n_decoder_layers",
                "latent_dim",
                "vision_backbone",
                "pretrained_backbone_weights",
            )
        },
        "image_side": side,
        "state_names": list(lp.STATE_NAMES),
        "control_hz": lp.CONTROL_HZ,
        "pretrain_epochs": pinfo.get("epochs"),
        "pretrain_lr": lp.PRETRAIN_LR,
        "batch_size": lp.BATCH_SIZE,
    }
    return lp.ACTAgentFactory, lp.CONTROL_HZ, config, notes


def _report(
    root,
    preset,
    rows,
    routes,
    seeds,
    rollout_cfg,
    factories,
    scorer_dirs,
    extra,
    r,
    t_start,
    policy="tfpp",
    notes=None,
):
    from vlaad_plugin import RiskToken
    from vlaad_plugin.closedloop import report, stats
    from vlaad_plugin.closedloop.rollout import run_episode
    from vlaad_plugin.scorer import VLAADScorer

    tests = stats.compare_rows(rows)
    per_tick = {}
    for row, records in rows.items():
        keys = ("policy", "token", "sim", "render")
        ticks = np.array([rec["ticks"] for rec in records], dtype=np.float64)
        per_tick[row] = {
            k: float(np.average([rec["timing_ms"][k] for rec in records], weights=ticks))
            for k in keys
        }
    # Risk traces of both tokens on one evaluation episode (the first with a collision).
    picked = _collision_episode(rows)
    plots = root / "plots"
    trace_info: dict[str, Any] = {}
    if picked is None:
        row, rec = "baseline", rows["baseline"][0]
        trace_info["note"] = "no evaluation episode had a collision; traces of the first episode"
    else:
        row, rec = picked
    route = next(rt for rt in routes if rt.name == rec["route"])
    agent = factories[row].build()
    replay = run_episode(
        agent, route, rec["seed"], dataclasses.replace(rollout_cfg, record_frames=True)
    )
    frames = replay.pop("frames")
    traces = {}
    for name, label in (("vlaad_mil", "VLAAD-MIL"), ("vlaad", "VLAAD (no MIL)")):
        token = RiskToken(VLAADScorer.from_pretrained(scorer_dirs[name]), frame_stride=1)
        traces[label] = [float(token.step(f)) for f in frames]
    frame_hz = rollout_cfg.control_hz / rollout_cfg.frame_stride
    collision = [i for i in replay["infractions"] if i["type"] != "stuck"]
    collision_s = collision[0]["tick"] / rollout_cfg.control_hz if collision else None
    title = f"{row} on {rec['route']} (seed {rec['seed']}): {replay['outcome']}" + (
        f", {collision[0]['type']} collision" if collision else ""
    )
    report.plot_risk_traces(
        traces, frame_hz, plots / "risk_traces.png", collision_s=collision_s, title=title
    )
    collision_frame = None if collision_s is None else int(collision_s * frame_hz)
    report.write_risk_gif(
        frames, traces, frame_hz, plots / "episode_risk.gif", collision_frame=collision_frame
    )
    trace_info.update(
        {
            "row": row,
            "route": rec["route"],
            "seed": rec["seed"],
            "replay_matches_evaluation": bool(
                abs(replay["km"] - rec["km"]) < 1e-6 and replay["outcome"] == rec["outcome"]
            ),
            "collision_s": collision_s,
            "traces": traces,
        }
    )
    notes = notes or [
        f"{len(routes)} routes x {len(seeds)} seed(s): routes are (held-out scenario configuration, "
        f"seed) pairs over {extra['held_out_configs']} (the collected dataset's val split).",
        "Policy data: expert demonstrations (hindsight labels = the expert's plan) on the train-split "
        "configurations; fine-tuning set shared by the three fine-tuned rows: "
        f"{extra['finetune_data'].get('rows')} rows ({extra['finetune_data'].get('policy_rows')} "
        "DAgger states of the pretrained policy labelled by the expert's plan).",
        f"Fine-tuning: {preset.finetune_epochs} epochs at lr {preset.finetune_lr:g} for each row.",
    ]
    results = report.build_results(
        rows,
        tests,
        routes=[rt.to_dict() for rt in routes],
        seeds=seeds,
        config={
            "preset": preset.to_dict(),
            "rollout": rollout_cfg.to_dict(),
            "command": " ".join(["vlaad", "demo", *sys.argv[2:]])
            if sys.argv[1:2] == ["demo"]
            else None,
            "notes": notes,
            "risk_trace_episode": {k: v for k, v in trace_info.items() if k != "traces"},
            **extra,
        },
        versions=_versions(),
        policy=policy,
        preset=preset.name,
        timings={
            "per_tick_ms": per_tick,
            "stages_s": r.seconds(),
            "total_s": time.perf_counter() - t_start,
        },
    )
    report.write_results_json(results, root / "results.json")
    atomic_write_text(root / "results.md", report.results_markdown(results))
    report.plot_ds_per_route(results, plots / "ds_per_route.png")
    traces_path = root / "eval" / "risk_traces.json"
    atomic_write_json(traces_path, trace_info, indent=1)
    return {"wilcoxon": tests}


def _finalise_timings(root: Path, r: _Run) -> None:
    from vlaad_plugin.closedloop import report

    path = root / "results.json"
    results = json.loads(path.read_text())
    results["timings"]["stages_s"] = r.seconds()
    results["timings"]["total_s"] = float(sum(r.seconds().values()))
    report.write_results_json(results, path)
    atomic_write_text(root / "results.md", report.results_markdown(results))


# ------------------------------------------------------------------------------- token preset
def token_demo(
    seconds: float = 8.0, seed: int = 0, control_hz: int = 20, frame_stride: int = 5
) -> dict:
    """Drive highway-fast with a RiskToken; returns the risk trace and the token's counters."""
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    from . import RiskToken, ScorerConfig, VLAADScorer

    env = gym.make(
        "highway-fast-v0",
        render_mode="rgb_array",
        config={
            "policy_frequency": control_hz,
            "simulation_frequency": control_hz,
            "screen_width": 128,
            "screen_height": 128,
            "scaling": 3.0,
            "duration": seconds,
        },
    )
    token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=seed), frame_stride=frame_stride)
    env.reset(seed=seed)
    trace, start = [], time.perf_counter()
    info: dict = {}
    for _tick in range(int(seconds * control_hz)):
        frame = None
        if _tick == 0 or token.needs_frame.any():
            frame = env.render()
            env.unwrapped.enable_auto_render = (
                False  # render() turns it on (redraws every sub-step)
            )
            if frame.min() == frame.max():
                raise RuntimeError(
                    "highway-env rendered a constant frame: is SDL_VIDEODRIVER=dummy set?"
                )
        trace.append(token.step(frame))
        _, _, terminated, truncated, info = env.step(1)  # IDLE: keep lane and speed
        if terminated or truncated:
            break
    env.close()
    return {
        "risk": np.asarray(trace),
        "stats": token.stats,
        "seconds": time.perf_counter() - start,
        "control_hz": control_hz,
        "frame_hz": control_hz / frame_stride,
        "crashed": bool(info.get("crashed")),
    }


def _run_token(args: argparse.Namespace) -> int:
    result = token_demo(seconds=args.seconds, seed=args.seed)
    risk, stats = result["risk"], result["stats"]
    print(
        f"RiskToken on highway-fast-v0: {result['control_hz']} Hz ticks, {result['frame_hz']:g} Hz "
        "frames, tiny random scorer (untrained: the values show the plumbing, not a trained risk)"
    )
    for tick in range(0, len(risk), result["control_hz"] // 2):
        bar = "#" * int(round(40 * float(risk[tick])))
        print(f"  t={tick / result['control_hz']:5.2f}s  risk={risk[tick]:.3f}  {bar}")
    print(
        f"ticks={stats['ticks']} backbone_calls={stats['backbone_calls']} "
        f"frames_preprocessed={stats['frames_preprocessed']} crashed={result['crashed']} "
        f"wall={result['seconds']:.1f}s"
    )
    return 0
