"""The LeRobot recipe's stages: LeRobot's ACT in the pipeline (`vlaad demo --policy lerobot`).

The same rows as the TF++ table, for LeRobot's ``ACTPolicy`` (the real class, trained from
scratch offline: ``pretrained_backbone_weights=None``):

- inputs: ``observation.image`` — the tick's frame block-averaged to at most 64 px
  (`policy_image`) — and ``observation.state`` = `STATE_NAMES`: the ego state of
  `vlaad_plugin.recipes.lerobot.data.ego_state` plus the route's target point 20 m ahead
  (`sim.navigation.route_target_point`, as the TF++ policy gets it; highway-env frames are
  world-aligned, so the route's direction is hard to read from pixels);
- outputs: chunks of ``CHUNK_SIZE`` continuous actions at the control rate (20 Hz), of which the
  frame stride (5) are executed: the policy is queried at the frame rate (4 Hz), on the ticks
  where the token takes a frame;
- data: LeRobotDatasets (v3, ``fps`` 20, every tick recorded so the chunks are exact); training
  uses the query ticks only (``FinetuneConfig.sample_every``).

Rows:

- ``baseline``: ACT behaviour-cloned on the privileged expert's demonstrations on the train-split
  configurations (`vlaad_plugin.recipes.lerobot.finetune.train_policy`, ACT's own L1 + KL loss);
- ``finetune_no_token`` / ``finetune_vlaad`` / ``finetune_vlaad_mil``: `recipes.lerobot.finetune.finetune`
  from the pretrained checkpoint, 5 epochs at lr 1e-4, on **one** shared set of states (fresh
  expert episodes + DAgger episodes where the pretrained policy drives half of the 4 Hz chunks, all
  labelled with the expert's action). The set is written twice, once with each token's causal risk
  as the last state entry (stepped at 20 Hz with ``frame_stride`` 5, exactly as in closed loop);
  the control row reads the VLAAD copy with its risk column dropped (same states, order, steps).

Checkpoints are LeRobot directories (config.json + model.safetensors + processor JSON; the token
rows with the adapter's risk record). Agents reach `closedloop.rollout.evaluate` as the picklable
`vlaad_plugin.recipes.lerobot.agent.ACTAgentFactory`.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.act.modeling_act import ACTPolicy
from tqdm.auto import tqdm

from vlaad_plugin.adapters import lerobot as adapter
from vlaad_plugin.closedloop.rollout import cached_agent
from vlaad_plugin.closedloop.routes import parse_config_name
from vlaad_plugin.policies.expert import PrivilegedExpert
from vlaad_plugin.rates import DEFAULT_RATES, Rates
from vlaad_plugin.recipes.base import FINETUNE_ROWS, Episode
from vlaad_plugin.recipes.diagnosis import ORACLE_COLUMN, diagnosis_risk
from vlaad_plugin.recipes.lerobot import finetune as ft
from vlaad_plugin.recipes.lerobot.agent import (
    MAX_IMAGE,
    STATE_NAMES,
    ACTAgentFactory,
    act_config,
    load_policy,
    policy_image,
    route_state,
)
from vlaad_plugin.recipes.lerobot.data import write_lerobot_dataset
from vlaad_plugin.sim.env import make_env, render_frame
from vlaad_plugin.sim.oracle import oracle_risk
from vlaad_plugin.token import RiskToken

__all__ = [
    "BATCH_SIZE",
    "PRETRAIN_LR",
    "ACTEpisodeTask",
    "act_demos",
    "act_finetune_data",
    "act_finetune_rows",
    "act_pretrain",
    "collect_episode",
    "risk_for_episode",
]

BATCH_SIZE = 16
PRETRAIN_LR = 3e-4  # from scratch; the fine-tune uses the paper's 1e-4


@dataclass(frozen=True)
class ACTEpisodeTask:
    """One demonstration (or DAgger) episode, picklable for the collection executors.

    Attributes:
        config_name: ``"<scenario>/v<variant>"``.
        seed: the env's reset seed (and the chunk draw's).
        seconds: episode length.
        frame_size: rendered frame side (the token's input; the policy image is `policy_image`).
        beta: share of 4 Hz chunks the expert drives (1: an expert demonstration).
        policy_dir: the plain ACT driving the other chunks (needed when ``beta < 1``).
        rates: the control rate (every tick recorded) and the frame rate (token frames, queries).
    """

    config_name: str
    seed: int
    seconds: float
    frame_size: int
    beta: float = 1.0
    policy_dir: str | None = None
    rates: Rates = DEFAULT_RATES

    def __post_init__(self) -> None:
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"ACTEpisodeTask.beta: expected a share in [0, 1], got {self.beta!r}")
        if self.beta < 1.0 and self.policy_dir is None:
            raise ValueError("ACTEpisodeTask: beta < 1 needs policy_dir (the policy that drives)")


_DRIVERS: dict[Any, Any] = {}  # the DAgger drivers of this process (`cached_agent`)


def collect_episode(task: ACTEpisodeTask) -> dict[str, np.ndarray]:
    """Drive one episode at the control rate; every tick is labelled with the expert's action.

    Returns:
        ``{"image": (T, s, s, 3) uint8 policy images, "state": (T, 7) float32, "action": (T, 2)
        float32 expert labels, "frames": (ceil(T / stride), S, S, 3) uint8 token frames (ticks 0,
        stride, ...), "oracle_risk": (T,) float32 (the diagnosis rows' risk of each state),
        "policy_ticks": () int (ticks the policy drove), "crashed": () bool}``.
    """
    control_hz, stride = int(task.rates.control_hz), task.rates.frame_stride
    driver = None
    if task.beta < 1.0:
        driver = cached_agent(ACTAgentFactory(task.policy_dir), _DRIVERS)
    scenario, variant = parse_config_name(task.config_name)
    env = make_env(
        scenario,
        variant=variant,
        frame_size=task.frame_size,
        control_hz=control_hz,
        simulation_hz=control_hz,
        observation="none",
        duration_s=float(task.seconds),
    )
    rng = np.random.default_rng(task.seed)
    expert = PrivilegedExpert()
    side = min(task.frame_size, MAX_IMAGE)
    images, states, actions, frames, oracle = [], [], [], [], []
    policy_ticks, crashed, expert_drives = 0, False, True
    try:
        env.reset(seed=int(task.seed))
        expert.reset()
        if driver is not None:
            driver.reset()
        for tick in range(int(round(task.seconds * control_hz))):
            frame = render_frame(env)
            if tick % stride == 0:
                frames.append(frame)
                expert_drives = task.beta >= 1.0 or bool(rng.random() < task.beta)
            images.append(policy_image(frame, side))
            states.append(route_state(env))
            oracle.append(oracle_risk(env))  # reads the state, never steps it
            label = np.asarray(expert.act(env), np.float32).reshape(2)  # every tick: its own clock
            actions.append(label)
            action = label
            if driver is not None:
                own = driver.act(env, frame)  # every tick, so its chunk queue stays aligned
                if not expert_drives:
                    action, policy_ticks = own, policy_ticks + 1
            _, _, terminated, truncated, info = env.step(action)
            if info.get("crashed"):
                crashed = True
            if terminated or truncated:
                break
    finally:
        env.close()
    return {
        "image": np.stack(images),
        "state": np.stack(states),
        "action": np.stack(actions),
        "frames": np.stack(frames),
        ORACLE_COLUMN: np.asarray(oracle, np.float32),
        "policy_ticks": np.array(policy_ticks),
        "crashed": np.array(crashed),
    }


def risk_for_episode(
    token: Any, episode: dict[str, np.ndarray], rates: Rates = DEFAULT_RATES
) -> np.ndarray:
    """The token's causal risk at every tick of ``episode``, stepped as in closed loop (reset, then
    a frame every ``rates.frame_stride`` ticks). Returns ``(T,)`` float32."""
    stride = rates.frame_stride
    if token.frame_stride != stride:
        raise ValueError(f"expected a token with frame_stride {stride}, got {token.frame_stride}")
    token.reset()
    frames = episode["frames"]
    risk = np.empty(len(episode["action"]), np.float32)
    for t in range(len(risk)):
        risk[t] = float(token.step(frames[t // stride] if t % stride == 0 else None))
    return risk


def _collect(tasks: list[ACTEpisodeTask], executor: Any, progress: bool, desc: str) -> list[dict]:
    if executor is None:
        return [collect_episode(t) for t in tasks]
    it = executor(collect_episode, tasks)
    if progress:
        it = tqdm(it, total=len(tasks), desc=desc, unit="ep")
    return list(it)


def _summary(episodes: list[dict], stride: int) -> dict[str, Any]:
    return {
        "episodes": len(episodes),
        "ticks": int(sum(len(e["action"]) for e in episodes)),
        "query_states": int(sum(math.ceil(len(e["action"]) / stride) for e in episodes)),
        "policy_ticks": int(sum(int(e["policy_ticks"]) for e in episodes)),
        "crashed": int(sum(bool(e["crashed"]) for e in episodes)),
    }


@contextlib.contextmanager
def _quiet_datasets() -> Iterator[None]:
    """No per-call "Map: ..." bars from Hugging Face ``datasets`` while LeRobot reads/writes."""
    was = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was:
            datasets.enable_progress_bars()


def _write(root: Path, episodes: list[dict], risk: list[np.ndarray] | None, rates: Rates) -> None:
    eps = (
        episodes
        if risk is None
        else [{**e, "risk": r} for e, r in zip(episodes, risk, strict=True)]
    )
    with _quiet_datasets():
        write_lerobot_dataset(
            root,
            eps,
            fps=int(rates.control_hz),
            with_risk=risk is not None,
            repo_id=f"vlaad/highway-{root.name}",
            overwrite=True,
            state_names=STATE_NAMES,
        )


def act_demos(
    episodes: Sequence[Episode],
    root: str | os.PathLike,
    *,
    frame_size: int,
    executor: Any = None,
    progress: bool = False,
    rates: Rates = DEFAULT_RATES,
) -> dict[str, Any]:
    """Expert demonstrations (`recipes.base.demo_episodes`), written as a LeRobotDataset at
    ``root`` (no risk: the pretrained policy has none)."""
    tasks = [
        ACTEpisodeTask(ep.config_name, ep.seed, ep.seconds, frame_size, rates=rates)
        for ep in episodes
    ]
    eps = _collect(tasks, executor, progress, "ACT demonstrations")
    _write(Path(root), eps, None, rates)
    return _summary(eps, rates.frame_stride)


def act_pretrain(
    dataset_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    epochs: int,
    seed: int,
    tiny: bool = False,
    log: Any = None,
    rates: Rates = DEFAULT_RATES,
) -> dict[str, Any]:
    """Behaviour-clone a fresh ACT on the demonstrations; saves the pretrained checkpoint."""
    stride = rates.frame_stride
    torch.manual_seed(seed)
    meta = LeRobotDatasetMetadata("local", root=Path(dataset_root))
    side = int(meta.features["observation.image"]["shape"][0])
    policy = ACTPolicy(act_config(side, tiny=tiny, rates=rates))
    cfg = ft.FinetuneConfig(
        epochs=epochs, lr=PRETRAIN_LR, batch_size=BATCH_SIZE, seed=seed, sample_every=stride
    )
    with _quiet_datasets():
        ds = ft.open_dataset(dataset_root, policy.config)
        pre, post = ft.make_processors(policy, ds)
        result = ft.train_policy(policy, pre, post, ds, cfg, log=log)
    ft.save_policy(result, out_dir)
    return {
        "samples": int((np.asarray(ds.hf_dataset["frame_index"]) % stride == 0).sum()),
        "steps": result.steps,
        "epochs": epochs,
        "lr": PRETRAIN_LR,
        "batch_size": BATCH_SIZE,
        "loss_first": result.epoch_losses[0],
        "loss_last": result.epoch_losses[-1],
        "seconds": float(sum(result.epoch_seconds)),
    }


def act_finetune_data(
    pretrained_dir: str | os.PathLike,
    episodes: Sequence[Episode],
    roots: dict[str, Path],
    scorer_dirs: dict[str, Path],
    *,
    frame_size: int,
    executor: Any = None,
    progress: bool = False,
    rates: Rates = DEFAULT_RATES,
    seed: int = 0,
) -> dict[str, Any]:
    """The shared fine-tuning states (`recipes.base.finetune_episodes`: expert episodes + DAgger
    episodes where the pretrained policy drives a share ``1 - beta`` of the chunks), written once
    per token (``roots["vlaad"]``, ``roots["vlaad_mil"]``) with that token's causal risk, and, for
    the diagnosis rows, with the oracle risk (``roots["oracle"]``) and the VLAAD-MIL risk of
    another episode (``roots["placebo"]``, `vlaad_plugin.recipes.diagnosis`)."""
    policy_dir = str(Path(pretrained_dir).resolve())
    tasks = [
        ACTEpisodeTask(
            ep.config_name,
            ep.seed,
            ep.seconds,
            frame_size,
            beta=ep.beta,
            policy_dir=None if ep.beta == 1.0 else policy_dir,
            rates=rates,
        )
        for ep in episodes
    ]
    eps = _collect(tasks, executor, progress, "ACT fine-tuning episodes")
    info = _summary(eps, rates.frame_stride)
    risks = {}
    for name in ("vlaad", "vlaad_mil"):
        token = RiskToken.from_pretrained(scorer_dirs[name], frame_stride=rates.frame_stride)
        risks[name] = [risk_for_episode(token, e, rates) for e in eps]
    if "oracle" in roots:
        risks["oracle"] = [e[ORACLE_COLUMN] for e in eps]
    if "placebo" in roots and len(eps) >= 2:
        lengths = [len(r) for r in risks["vlaad_mil"]]
        ids = np.repeat(np.arange(len(eps)), lengths)
        flat = diagnosis_risk(
            "placebo", {"episode": ids}, mil_risk=np.concatenate(risks["vlaad_mil"]), seed=seed
        )
        risks["placebo"] = np.split(flat, np.cumsum(lengths)[:-1])
    for name, risk in risks.items():
        _write(Path(roots[name]), eps, risk, rates)
        info[f"mean_risk_{name}"] = float(np.concatenate(risk).mean())
    return info


def act_finetune_rows(
    pretrained_dir: str | os.PathLike,
    roots: dict[str, Path],
    row_dirs: dict[str, Path],
    *,
    epochs: int,
    lr: float,
    seed: int,
    log: Any = None,
    rates: Rates = DEFAULT_RATES,
    rows: Sequence[tuple[str, str | None]] = FINETUNE_ROWS,
) -> dict[str, Any]:
    """The three fine-tuned rows from one pretrained ACT and one set of states (same epochs, lr,
    seed, data order); the control row reads the VLAAD copy with its risk column dropped.

    ``rows``: ``(row, dataset)`` pairs; the diagnosis rows pass ``("finetune_oracle", "oracle")``
    / ``("finetune_placebo", "placebo")`` (their datasets in ``roots``)."""
    pretrained = load_policy(pretrained_dir, with_token=False)
    pre, post = adapter.load_processors(pretrained_dir)
    cfg = ft.FinetuneConfig(
        epochs=epochs, lr=lr, batch_size=BATCH_SIZE, seed=seed, sample_every=rates.frame_stride
    )
    out = {}
    for row, scorer in rows:
        t0 = time.perf_counter()
        with _quiet_datasets():
            result = ft.finetune(
                pretrained,
                pre,
                post,
                roots[scorer or "vlaad"],
                cfg,
                with_risk=scorer is not None,
                output_dir=row_dirs[row],
                log=log,
            )
        out[row] = {
            "epochs": epochs,
            "lr": lr,
            "steps": result.steps,
            "final_loss": result.epoch_losses[-1],
            "seconds": time.perf_counter() - t0,
        }
        if scorer is not None:
            weights = adapter.risk_parameters(result.policy).values()
            out[row]["risk_weight_max_abs"] = max(float(p.detach().abs().max()) for p in weights)
    return out
