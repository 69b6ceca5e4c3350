"""The closed-loop table for a LeRobot policy: `vlaad demo --policy lerobot` (ACT).

The same rows as the TF++ table, for LeRobot's ``ACTPolicy`` (the real class, trained from
scratch offline: ``pretrained_backbone_weights=None``):

- inputs: ``observation.image`` — the tick's frame block-averaged to at most 64 px
  (`policy_image`) — and ``observation.state`` = `STATE_NAMES`: the ego state of
  `vlaad_plugin.lerobot_data.ego_state` plus the route's target point 20 m ahead
  (`closedloop.demos.route_target_point`, as the TF++ policy gets it; highway-env frames are
  world-aligned, so the route's direction is hard to read from pixels);
- outputs: chunks of ``CHUNK_SIZE`` continuous actions at 20 Hz, of which ``FRAME_STRIDE`` (5) are
  executed: the policy is queried at 4 Hz, on the ticks where the token takes a frame;
- data: LeRobotDatasets (v3, ``fps`` 20, every tick recorded so the chunks are exact); training
  uses the query ticks only (``FinetuneConfig.sample_every``).

Rows:

- ``baseline``: ACT behaviour-cloned on the privileged expert's demonstrations on the train-split
  configurations (`vlaad_plugin.finetune_lerobot.train_policy`, ACT's own L1 + KL loss);
- ``finetune_no_token`` / ``finetune_vlaad`` / ``finetune_vlaad_mil``: `finetune_lerobot.finetune`
  from the pretrained checkpoint, 5 epochs at lr 1e-4, on **one** shared set of states (fresh
  expert episodes + DAgger episodes where the pretrained policy drives half of the 4 Hz chunks, all
  labelled with the expert's action). The set is written twice, once with each token's causal risk
  as the last state entry (stepped at 20 Hz with ``frame_stride`` 5, exactly as in closed loop);
  the control row reads the VLAAD copy with its risk column dropped (same states, order, steps).

Checkpoints are LeRobot directories (config.json + model.safetensors + processor JSON; the token
rows with the adapter's risk record). Agents reach `closedloop.rollout.evaluate` as the picklable
`ACTAgentFactory`.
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

import numpy as np

from vlaad_plugin.closedloop.rollout import CheckpointAgentFactory, cached_agent
from vlaad_plugin.lerobot_data import STATE_NAMES as _EGO_STATE_NAMES

__all__ = [
    "CHUNK_SIZE",
    "CONTROL_HZ",
    "FRAME_STRIDE",
    "STATE_NAMES",
    "ACTAgentFactory",
    "ACTEpisodeTask",
    "act_config",
    "act_demos",
    "act_finetune_data",
    "act_finetune_rows",
    "act_pretrain",
    "collect_episode",
    "policy_image",
    "risk_for_episode",
    "route_state",
]

CONTROL_HZ = 20  # the rollout's control rate (closedloop.rollout.RolloutConfig.control_hz)
FRAME_STRIDE = 5  # 4 Hz: token frames and ACT queries
CHUNK_SIZE = 10  # predicted actions per query (0.5 s); FRAME_STRIDE of them are executed
MAX_IMAGE = 64  # policy image side at most (pixels)
BATCH_SIZE = 16
PRETRAIN_LR = 3e-4  # from scratch; the fine-tune uses the paper's 1e-4
STATE_NAMES: tuple[str, ...] = (*_EGO_STATE_NAMES, "target_x", "target_y")
_ROWS = (
    ("finetune_no_token", None),
    ("finetune_vlaad", "vlaad"),
    ("finetune_vlaad_mil", "vlaad_mil"),
)


def _parse(config_name: str) -> tuple[str, int]:
    scenario, _, v = config_name.rpartition("/v")
    return scenario, int(v)


# ---- observations ---------------------------------------------------------------------------
def policy_image(frame: np.ndarray, max_side: int = MAX_IMAGE) -> np.ndarray:
    """``(S, S, 3)`` uint8 frame -> ``(s, s, 3)`` uint8 with ``s <= max_side``: the mean of
    ``k x k`` pixel blocks, ``k = ceil(S / max_side)`` (a remainder row/column is dropped).
    The same function feeds the datasets and the closed-loop agent, so both see identical pixels."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"expected an (S, S, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    k = max(1, math.ceil(frame.shape[0] / max_side))
    if k == 1:
        return np.ascontiguousarray(frame)
    s = frame.shape[0] // k
    blocks = frame[: s * k, : s * k].reshape(s, k, s, k, 3).astype(np.float32)
    return np.rint(blocks.mean(axis=(1, 3))).astype(np.uint8)  # (s, s, 3)


def route_state(env: Any) -> np.ndarray:
    """``(7,)`` float32 `STATE_NAMES`: ego state + route target point (ego frame, metres)."""
    from vlaad_plugin.closedloop.demos import route_target_point
    from vlaad_plugin.lerobot_data import ego_state

    return np.concatenate([ego_state(env), route_target_point(env)]).astype(np.float32)


def act_config(image_side: int, *, tiny: bool = False) -> Any:
    """A small ``ACTConfig`` for CPU training: image + `STATE_NAMES` in, 2-D actions out."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig

    width = 32 if tiny else 64
    return ACTConfig(
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, image_side, image_side)),
            "observation.state": PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        pretrained_backbone_weights=None,  # offline: no ImageNet download (NOTES.md)
        device="cpu",
        chunk_size=CHUNK_SIZE,
        n_action_steps=FRAME_STRIDE,
        dim_model=width,
        n_heads=4,
        dim_feedforward=2 * width,
        n_encoder_layers=2,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=16,
    )


# ---- closed-loop agent ------------------------------------------------------------------------
class _ACTAgent:
    """An ACT policy behind the rollout protocol.

    Every tick the token (if any) is stepped with the frame; every `FRAME_STRIDE` ticks the policy
    is queried with a fresh observation through its LeRobot pre-processor and the next
    ``n_action_steps`` actions of its chunk fill ACT's own queue (``select_action``).
    """

    def __init__(self, policy: Any, pre: Any, post: Any, token: Any = None) -> None:
        if getattr(policy.config, "temporal_ensemble_coeff", None) is not None:
            raise ValueError(
                "expected an ACT without temporal ensembling (it reads an observation every tick); "
                "this agent queries the policy every n_action_steps ticks"
            )
        self.policy, self.pre, self.post, self.token = policy, pre, post, token
        self.every = int(policy.config.n_action_steps)
        self.image_side = int(policy.config.input_features["observation.image"].shape[-1])
        self._tick, self._batch = 0, None

    def reset(self) -> None:
        self.policy.reset()
        self.pre.reset()
        if self.token is not None:
            self.token.reset()
        self._tick, self._batch = 0, None

    def observation(self, env: Any, frame: np.ndarray, risk: float | None) -> dict[str, Any]:
        import torch

        image = policy_image(frame, self.image_side)
        if image.shape[0] != self.image_side:
            raise ValueError(
                f"frame {frame.shape} gives a {image.shape[0]} px policy image; the policy was "
                f"trained on {self.image_side} px (run the rollout at the dataset's frame size)"
            )
        state = route_state(env)
        if risk is not None:
            state = np.append(state, np.float32(risk))
        return {
            "observation.image": torch.from_numpy(image).permute(2, 0, 1).float() / 255.0,
            "observation.state": torch.from_numpy(state),
        }

    def act(self, env: Any, frame: np.ndarray) -> np.ndarray:
        import torch

        risk = None if self.token is None else float(self.token.step(frame))
        if self._tick % self.every == 0:  # ACT's queue is empty: it reads this observation
            self._batch = self.pre(self.observation(env, frame, risk))
        self._tick += 1
        with torch.no_grad():
            action = self.post(self.policy.select_action(self._batch))
        return np.clip(np.asarray(action, np.float32).reshape(2), -1.0, 1.0)


def _load_policy(policy_dir: str | os.PathLike, with_token: bool) -> Any:
    from vlaad_plugin.adapters import lerobot as adapter

    patched = (Path(policy_dir) / adapter.RISK_MARKER_FILE).is_file()
    if patched != with_token:
        raise ValueError(
            f"{policy_dir}: expected a risk-injected ACT with a scorer and a plain one without, got "
            f"{'a risk-injected' if patched else 'a plain'} checkpoint "
            f"{'with' if with_token else 'without'} a scorer"
        )
    if patched:
        return adapter.from_pretrained(policy_dir)
    from lerobot.policies.act.modeling_act import ACTPolicy

    policy = ACTPolicy.from_pretrained(str(policy_dir))
    policy.eval()
    return policy


@dataclass(frozen=True)
class ACTAgentFactory(CheckpointAgentFactory):
    """Builds a closed-loop ACT agent; ``policy_dir`` is a LeRobot checkpoint directory
    (`finetune_lerobot.save_policy`)."""

    frame_stride: int = FRAME_STRIDE

    def build(self) -> Any:
        from vlaad_plugin.adapters import lerobot as adapter

        policy = _load_policy(self.policy_dir, self.scorer_dir is not None)
        pre, post = adapter.load_processors(self.policy_dir)
        return _ACTAgent(policy, pre, post, self.token())


# ---- episodes -----------------------------------------------------------------------------------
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
    """

    config_name: str
    seed: int
    seconds: float
    frame_size: int
    beta: float = 1.0
    policy_dir: str | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"ACTEpisodeTask.beta: expected a share in [0, 1], got {self.beta!r}")
        if self.beta < 1.0 and self.policy_dir is None:
            raise ValueError("ACTEpisodeTask: beta < 1 needs policy_dir (the policy that drives)")


_DRIVERS: dict[Any, Any] = {}  # the DAgger drivers of this process (`cached_agent`)


def collect_episode(task: ACTEpisodeTask) -> dict[str, np.ndarray]:
    """Drive one episode at 20 Hz; every tick is labelled with the privileged expert's action.

    Returns:
        ``{"image": (T, s, s, 3) uint8 policy images, "state": (T, 7) float32, "action": (T, 2)
        float32 expert labels, "frames": (ceil(T / 5), S, S, 3) uint8 token frames (ticks 0, 5,
        ...), "policy_ticks": () int (ticks the policy drove), "crashed": () bool}``.
    """
    from vlaad_plugin.policies.expert import PrivilegedExpert
    from vlaad_plugin.sim.env import make_env, render_frame

    driver = None
    if task.beta < 1.0:
        driver = cached_agent(ACTAgentFactory(task.policy_dir), _DRIVERS)
    scenario, variant = _parse(task.config_name)
    env = make_env(
        scenario,
        variant=variant,
        frame_size=task.frame_size,
        control_hz=CONTROL_HZ,
        simulation_hz=CONTROL_HZ,
        observation="none",
        duration_s=float(task.seconds),
    )
    rng = np.random.default_rng(task.seed)
    expert = PrivilegedExpert()
    side = min(task.frame_size, MAX_IMAGE)
    images, states, actions, frames = [], [], [], []
    policy_ticks, crashed, expert_drives = 0, False, True
    try:
        env.reset(seed=int(task.seed))
        expert.reset()
        if driver is not None:
            driver.reset()
        for tick in range(int(round(task.seconds * CONTROL_HZ))):
            frame = render_frame(env)
            if tick % FRAME_STRIDE == 0:
                frames.append(frame)
                expert_drives = task.beta >= 1.0 or bool(rng.random() < task.beta)
            images.append(policy_image(frame, side))
            states.append(route_state(env))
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
        "policy_ticks": np.array(policy_ticks),
        "crashed": np.array(crashed),
    }


def risk_for_episode(token: Any, episode: dict[str, np.ndarray]) -> np.ndarray:
    """The token's causal risk at every tick of ``episode``, stepped as in closed loop (reset, then
    a frame every `FRAME_STRIDE` ticks at 20 Hz). Returns ``(T,)`` float32."""
    if token.frame_stride != FRAME_STRIDE:
        raise ValueError(
            f"expected a token with frame_stride {FRAME_STRIDE}, got {token.frame_stride}"
        )
    token.reset()
    frames = episode["frames"]
    risk = np.empty(len(episode["action"]), np.float32)
    for t in range(len(risk)):
        risk[t] = float(token.step(frames[t // FRAME_STRIDE] if t % FRAME_STRIDE == 0 else None))
    return risk


def _collect(tasks: list[ACTEpisodeTask], executor: Any, progress: bool, desc: str) -> list[dict]:
    if executor is None:
        return [collect_episode(t) for t in tasks]
    it = executor(collect_episode, tasks)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, total=len(tasks), desc=desc, unit="ep")
    return list(it)


def _summary(episodes: list[dict]) -> dict[str, Any]:
    return {
        "episodes": len(episodes),
        "ticks": int(sum(len(e["action"]) for e in episodes)),
        "query_states": int(sum(math.ceil(len(e["action"]) / FRAME_STRIDE) for e in episodes)),
        "policy_ticks": int(sum(int(e["policy_ticks"]) for e in episodes)),
        "crashed": int(sum(bool(e["crashed"]) for e in episodes)),
    }


@contextlib.contextmanager
def _quiet_datasets() -> Iterator[None]:
    """No per-call "Map: ..." bars from Hugging Face ``datasets`` while LeRobot reads/writes."""
    import datasets

    was = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was:
            datasets.enable_progress_bars()


def _write(root: Path, episodes: list[dict], risk: list[np.ndarray] | None) -> None:
    from vlaad_plugin.lerobot_data import write_lerobot_dataset

    eps = (
        episodes
        if risk is None
        else [{**e, "risk": r} for e, r in zip(episodes, risk, strict=True)]
    )
    with _quiet_datasets():
        write_lerobot_dataset(
            root,
            eps,
            fps=CONTROL_HZ,
            with_risk=risk is not None,
            repo_id=f"vlaad/highway-{root.name}",
            overwrite=True,
            state_names=STATE_NAMES,
        )


# ---- stages -----------------------------------------------------------------------------------
def act_demos(
    train_configs: Sequence[str],
    root: str | os.PathLike,
    *,
    episodes: int,
    seconds: float,
    frame_size: int,
    seed: int,
    seed_base: int,
    executor: Any = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Expert demonstrations on every train configuration, written as a LeRobotDataset at
    ``root`` (no risk: the pretrained policy has none)."""
    tasks = [
        ACTEpisodeTask(c, seed_base + 1000 * seed + 100 * e + k, seconds, frame_size)
        for e in range(episodes)
        for k, c in enumerate(train_configs)
    ]
    eps = _collect(tasks, executor, progress, "ACT demonstrations")
    _write(Path(root), eps, None)
    return _summary(eps)


def act_pretrain(
    dataset_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    epochs: int,
    seed: int,
    tiny: bool = False,
    log: Any = None,
) -> dict[str, Any]:
    """Behaviour-clone a fresh ACT on the demonstrations; saves the pretrained checkpoint."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.act.modeling_act import ACTPolicy

    from vlaad_plugin import finetune_lerobot as ft

    torch.manual_seed(seed)
    meta = LeRobotDatasetMetadata("local", root=Path(dataset_root))
    policy = ACTPolicy(act_config(int(meta.features["observation.image"]["shape"][0]), tiny=tiny))
    cfg = ft.FinetuneConfig(
        epochs=epochs, lr=PRETRAIN_LR, batch_size=BATCH_SIZE, seed=seed, sample_every=FRAME_STRIDE
    )
    with _quiet_datasets():
        ds = ft.open_dataset(dataset_root, policy.config)
        pre, post = ft.make_processors(policy, ds)
        result = ft.train_policy(policy, pre, post, ds, cfg, log=log)
    ft.save_policy(result, out_dir)
    return {
        "samples": int((np.asarray(ds.hf_dataset["frame_index"]) % FRAME_STRIDE == 0).sum()),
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
    train_configs: Sequence[str],
    roots: dict[str, Path],
    scorer_dirs: dict[str, Path],
    *,
    expert_episodes: int,
    expert_seconds: float,
    dagger_episodes: int,
    dagger_seconds: float,
    frame_size: int,
    seed: int,
    seed_base: int,
    executor: Any = None,
    progress: bool = False,
) -> dict[str, Any]:
    """The shared fine-tuning states (expert episodes + DAgger episodes with beta 0.5), written
    once per token (``roots["vlaad"]``, ``roots["vlaad_mil"]``) with that token's causal risk."""
    from vlaad_plugin import RiskToken

    policy_dir = str(Path(pretrained_dir).resolve())
    plan = [(e, 1.0, expert_seconds, 0) for e in range(expert_episodes)]
    plan += [(e, 0.5, dagger_seconds, 500) for e in range(dagger_episodes)]
    tasks = [
        ACTEpisodeTask(
            train_configs[e % len(train_configs)],
            seed_base + offset + 1000 * seed + e,
            seconds,
            frame_size,
            beta=beta,
            policy_dir=None if beta == 1.0 else policy_dir,
        )
        for e, beta, seconds, offset in plan
    ]
    eps = _collect(tasks, executor, progress, "ACT fine-tuning episodes")
    info = _summary(eps)
    for name in ("vlaad", "vlaad_mil"):
        token = RiskToken.from_pretrained(scorer_dirs[name], frame_stride=FRAME_STRIDE)
        risk = [risk_for_episode(token, e) for e in eps]
        _write(Path(roots[name]), eps, risk)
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
) -> dict[str, Any]:
    """The three fine-tuned rows from one pretrained ACT and one set of states (same epochs, lr,
    seed, data order); the control row reads the VLAAD copy with its risk column dropped."""
    from vlaad_plugin import finetune_lerobot as ft
    from vlaad_plugin.adapters import lerobot as adapter

    pretrained = _load_policy(pretrained_dir, with_token=False)
    pre, post = adapter.load_processors(pretrained_dir)
    cfg = ft.FinetuneConfig(
        epochs=epochs, lr=lr, batch_size=BATCH_SIZE, seed=seed, sample_every=FRAME_STRIDE
    )
    out = {}
    for row, scorer in _ROWS:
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
