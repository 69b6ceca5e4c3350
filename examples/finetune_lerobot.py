"""Pretrain a small LeRobot ACT policy on highway-env demos, inject the risk token, fine-tune 5 epochs.

Runs offline on a fresh machine (no hub: ``pretrained_backbone_weights=None``):

    ./run python examples/finetune_lerobot.py                 # tiny budgets, a few minutes on CPU
    ./run python examples/finetune_lerobot.py --scorer runs/scorer --episodes 40 --steps 80

1. the privileged expert drives a highway-env scenario (``vlaad_plugin.sim``); frames, state and
   continuous actions are written as a local ``LeRobotDataset`` with the token's causal risk as
   the last state entry;
2. an ACT (or Diffusion) policy is pretrained on those demos *without* the risk → the
   "pretrained checkpoint";
3. ``inject_risk`` adds the token (identical outputs at init: checked and printed), then the paper's
   fine-tune (5 epochs, lr 1e-4) runs with the token and, as the control, without it;
4. both are saved; the patched one is reloaded strictly and driven closed-loop through LeRobot's
   processor pipeline, the ``RiskTokenProcessorStep`` feeding it the camera frame.

Without ``--scorer`` the token uses a random tiny scorer: the plumbing is real, the risk is noise.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["main"]


def _parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/lerobot_example"))
    p.add_argument("--policy", choices=["act", "diffusion"], default="act")
    p.add_argument(
        "--scorer", type=Path, default=None, help="VLAADScorer directory (default: tiny random)"
    )
    p.add_argument(
        "--scenario",
        default="highway",
        help="vlaad_plugin.sim scenario driven by the privileged expert, or 'none' for plain "
        "highway-fast-v0 with the IDM shadow expert",
    )
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=30, help="policy steps per episode (4 Hz)")
    p.add_argument("--frame-size", type=int, default=64)
    p.add_argument("--pretrain-epochs", type=int, default=3)
    p.add_argument("--pretrain-lr", type=float, default=1e-4)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--rollout-steps", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def _make_policy(kind: str, features: dict, n_state: int):
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {
        "observation.image": features["observation.image"],
        "observation.state": PolicyFeature(FeatureType.STATE, (n_state,)),
    }
    outputs = {"action": features["action"]}
    common = {
        "input_features": inputs,
        "output_features": outputs,
        "pretrained_backbone_weights": None,  # offline: no ImageNet download
        "device": "cpu",
    }
    if kind == "act":
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        cfg = ACTConfig(
            **common, dim_model=64, n_heads=4, dim_feedforward=128, n_encoder_layers=2,
            n_vae_encoder_layers=1, chunk_size=8, n_action_steps=4, latent_dim=16,
        )  # fmt: skip
        return ACTPolicy(cfg)
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = DiffusionConfig(
        **common, down_dims=(32, 64), horizon=8, n_action_steps=4, n_obs_steps=2,
        diffusion_step_embed_dim=32, spatial_softmax_num_keypoints=16, num_inference_steps=10,
        crop_shape=None, use_group_norm=True, n_groups=8,
    )  # fmt: skip
    return DiffusionPolicy(cfg)


def _max_diff_at_init(base, patched, pre, pre_r, dataset, samples: int = 8) -> float:
    """Max |action(original) - action(patched)| over dataset frames and risk values 0, 0.5, 1,
    each through its own preprocessor (the patched one normalises the risk too)."""
    worst = 0.0
    for i in np.linspace(0, len(dataset) - 1, samples).astype(int):
        item = dataset[int(i)]
        image, state = item["observation.image"], item["observation.state"][..., :-1]
        if image.ndim == 4:  # Diffusion history (n_obs, C, H, W): take the current frame
            image, state = image[-1], state[-1]
        torch.manual_seed(0)
        base.reset()
        want = base.select_action(pre({"observation.image": image, "observation.state": state}))
        for risk in (0.0, 0.5, 1.0):
            obs = {
                "observation.image": image,
                "observation.state": torch.cat([state, torch.tensor([risk])]),
            }
            torch.manual_seed(0)
            patched.reset()
            got = patched.select_action(pre_r(obs))
            worst = max(worst, float((got - want).abs().max()))
    return worst


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    torch.manual_seed(args.seed)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    from lerobot.utils.feature_utils import dataset_to_policy_features

    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
    from vlaad_plugin.adapters import lerobot as adapter
    from vlaad_plugin.recipes.lerobot import finetune as ft
    from vlaad_plugin.recipes.lerobot.data import (
        STATE_NAMES,
        DemoConfig,
        collect_episodes,
        ego_state,
        make_demo_env,
        render_frame,
        write_lerobot_dataset,
    )  # fmt: skip

    def make_token() -> RiskToken:
        # one frame per 4 Hz policy step: stride 1 (the paper's 20 Hz ticks would use stride 5)
        if args.scorer is not None:
            return RiskToken.from_pretrained(args.scorer, frame_stride=1)
        return RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=args.seed), frame_stride=1)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    demo_cfg = DemoConfig(
        scenario=None if args.scenario == "none" else args.scenario,
        episodes=args.episodes,
        max_steps=args.steps,
        frame_size=args.frame_size,
        seed=args.seed,
    )

    # 1. expert demonstrations -> LeRobotDataset (risk recorded as the last state entry)
    t = time.perf_counter()
    episodes = list(collect_episodes(demo_cfg, token=make_token()))
    timings["collect_s"] = time.perf_counter() - t
    t = time.perf_counter()
    ds = write_lerobot_dataset(
        out / "dataset", episodes, fps=demo_cfg.policy_frequency, with_risk=True, overwrite=True
    )
    timings["write_dataset_s"] = time.perf_counter() - t
    crashes = sum(bool(e["crashed"]) for e in episodes)
    print(f"dataset: {ds.meta.total_episodes} episodes, {len(ds)} frames, {crashes} expert crashes")

    # 2. pretrain without the risk -> the "pretrained checkpoint"
    features = dataset_to_policy_features(ds.meta.features)
    policy = _make_policy(args.policy, features, len(STATE_NAMES))
    train_ds = ft.open_dataset(ds, policy.config)
    pre, post = ft.make_processors(policy, train_ds)
    pcfg = ft.FinetuneConfig(
        epochs=args.pretrain_epochs, lr=args.pretrain_lr, batch_size=args.batch_size, seed=args.seed
    )
    t = time.perf_counter()
    pretrained = ft.train_policy(policy, pre, post, train_ds, pcfg, drop_risk=True, log=print)
    timings["pretrain_s"] = time.perf_counter() - t
    ft.save_policy(pretrained, out / "pretrained")

    # 3. inject: identical at init
    patched = adapter.inject_risk(pretrained.policy).eval()
    pre_r, _ = adapter.inject_risk_processors(pre, post, state_dim=len(STATE_NAMES))
    max_diff = _max_diff_at_init(pretrained.policy.eval(), patched, pre, pre_r, train_ds)
    print(f"max |action diff| at init over risk in {{0, 0.5, 1}}: {max_diff:.3g}")

    # 4. the paper's fine-tune: 5 epochs at lr 1e-4, with and without the token
    fcfg = ft.FinetuneConfig(
        epochs=args.epochs, lr=args.lr, batch_size=args.batch_size, seed=args.seed
    )
    results = {}
    for name, with_risk in (("finetuned_vlaad", True), ("finetuned_no_vlaad", False)):
        print(f"fine-tune {name}:")
        results[name] = ft.finetune(
            pretrained.policy,
            pre,
            post,
            ds,
            fcfg,
            with_risk=with_risk,
            output_dir=out / name,
            log=print,
        )
    moved = max(
        float(p.detach().abs().max())
        for p in adapter.risk_parameters(results["finetuned_vlaad"].policy).values()
    )
    print(f"max |risk_weight| after fine-tuning: {moved:.3g}")

    # 5. strict reload + closed-loop drive through the processor pipeline with the live token
    policy_l = adapter.from_pretrained(out / "finetuned_vlaad")
    token = make_token()
    pre_l, post_l = adapter.load_processors(out / "finetuned_vlaad")
    pre_l = adapter.add_risk_token_step(pre_l, token, state_dim=len(STATE_NAMES))
    env = make_demo_env(demo_cfg)
    env.reset(seed=10_000 + args.seed)
    policy_l.reset()
    pre_l.reset()
    t = time.perf_counter()
    risks = []
    for _ in range(args.rollout_steps):
        frame = render_frame(env)
        obs = {
            "observation.image": torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0,
            "observation.state": torch.from_numpy(ego_state(env)),
        }
        batch = pre_l(obs)
        risks.append(float(token.probability[0]))
        action = post_l(policy_l.select_action(batch))[0].numpy()
        _, _, terminated, truncated, _ = env.step(np.clip(action, -1, 1))
        if terminated or truncated:
            break
    env.close()
    timings["rollout_s_per_step"] = (time.perf_counter() - t) / max(len(risks), 1)
    timings["total_s"] = time.perf_counter() - t_all

    summary = {
        "policy": args.policy,
        "frames": len(ds),
        "max_abs_diff_at_init": max_diff,
        "pretrain_epoch_s": pretrained.epoch_seconds,
        "finetune_epoch_s": {k: r.epoch_seconds for k, r in results.items()},
        "finetune_losses": {k: r.epoch_losses for k, r in results.items()},
        "risk_weight_max_abs": moved,
        "rollout_risks": risks,
        "timings": timings,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for k, v in timings.items():
        print(f"{k}: {v:.2f}")
    for k, r in results.items():
        print(
            f"{k}: {np.mean(r.epoch_seconds):.2f} s/epoch, losses {[round(x, 4) for x in r.epoch_losses]}"
        )
    print(f"saved under {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
