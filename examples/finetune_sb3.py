"""Fine-tune a Stable-Baselines3 driving policy with the VLAAD risk token, and the w/o-VLAAD control.

    ./run python examples/finetune_sb3.py                         # PPO on highway, small budgets
    ./run python examples/finetune_sb3.py --algo SAC --modes rl --scorer runs/scorer
    ./run python examples/finetune_sb3.py --check-exactness       # max |diff| at init, all algos

Steps: (1) pretrain a small SB3 model by behaviour cloning on the privileged expert's demonstrations
(or load one with --pretrained DIR); (2) inject the risk token (`adapters.sb3.inject_risk`) and check
that every output is unchanged at init; (3) fine-tune 5 epochs at lr 1e-4, with the token and without
it (the control), by behaviour cloning on expert-relabelled states and/or RL (`model.learn`);
(4) save every model as config.json + policy.safetensors and print timings. Runs offline on a CPU.
Without --scorer the token comes from a random tiny scorer: the pipeline runs, the risk means nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("OMP_NUM_THREADS", "2")

__all__ = ["main"]

ALGOS = ("PPO", "A2C", "SAC", "TD3", "DQN")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--algo", default="PPO", choices=ALGOS[:4], help="SB3 algorithm (continuous control)"
    )
    p.add_argument("--scenario", default="highway", help="vlaad_plugin.sim scenario")
    p.add_argument("--modes", default="bc,rl", help="comma list of fine-tuning modes: bc, rl")
    p.add_argument("--scorer", default=None, help="scorer directory (VLAADScorer.save_pretrained)")
    p.add_argument(
        "--pretrained", default=None, help="pretrained model dir (save_pretrained format)"
    )
    p.add_argument(
        "--pretrain-states", type=int, default=400, help="expert states for pre-training"
    )
    p.add_argument("--pretrain-epochs", type=int, default=100)
    p.add_argument("--pretrain-lr", type=float, default=1e-3)
    p.add_argument(
        "--bc-states", type=int, default=200, help="expert-relabelled states for fine-tuning"
    )
    p.add_argument("--rl-steps", type=int, default=64, help="env steps per RL fine-tuning epoch")
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--frame-size", type=int, default=64)
    p.add_argument(
        "--vehicles", type=int, default=10, help="highway-env vehicles_count (cost ~ n^2)"
    )
    p.add_argument("--duration", type=float, default=20.0, help="episode length [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="runs/finetune_sb3")
    p.add_argument("--check-exactness", action="store_true", help="only print max |diff| at init")
    return p.parse_args(argv)


def make_env(args: argparse.Namespace, observation: str = "kinematics"):
    from vlaad_plugin.sim.env import make_env as sim_make_env

    return sim_make_env(
        args.scenario,
        seed=args.seed,
        frame_size=args.frame_size,
        control_hz=4,
        simulation_hz=12,
        frame_hz=4,
        observation=observation,
        duration_s=args.duration,
        vehicles_count=args.vehicles,
    )


def new_model(algo: str, env, seed: int, policy: str = "MlpPolicy", **policy_kwargs):
    import stable_baselines3 as sb3

    kwargs: dict = {"seed": seed, "device": "cpu", "verbose": 0}
    if algo in ("PPO", "A2C"):
        kwargs["n_steps"] = 64
    if algo == "PPO":
        kwargs["batch_size"] = 64
    if algo in ("SAC", "TD3", "DQN"):
        kwargs.update(buffer_size=5_000, learning_starts=0, batch_size=64)
    return getattr(sb3, algo)(policy, env, policy_kwargs=policy_kwargs or None, **kwargs)


def check_exactness(args: argparse.Namespace) -> int:
    """Max |patched - original| over 256 random states/risks for every algorithm and policy kind."""
    import gymnasium as gym

    from vlaad_plugin.adapters.sb3 import init_discrepancy, inject_risk

    vector = make_env(args)
    image = make_env(args, observation="rgb")
    print(f"{'algorithm':9s} {'policy':10s} {'max |diff|':>10s}  outputs compared")
    worst = 0.0
    for algo in ALGOS:
        for policy, env in (("MlpPolicy", vector), ("CnnPolicy", image)):
            env_for = env
            if algo == "DQN":  # discrete actions: highway-env's meta-actions stand in
                env_for = gym.wrappers.TransformAction(
                    env,
                    lambda a: [(-1.0, 0.0), (0.0, 0.0), (1.0, 0.0)][int(a)],
                    gym.spaces.Discrete(3),
                )
            kw = (
                {"features_extractor_kwargs": {"features_dim": 64}} if policy == "CnnPolicy" else {}
            )
            model = new_model(algo, env_for, args.seed, policy, **kw)
            diff = init_discrepancy(model, inject_risk(model), n_states=256, seed=args.seed)
            worst = max(worst, max(diff.values()))
            print(f"{algo:9s} {policy:10s} {max(diff.values()):10.3g}  {', '.join(sorted(diff))}")
    print(f"worst max |diff| = {worst:.3g} (rule: <= 1e-5)")
    return 0 if worst <= 1e-5 else 1


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if args.check_exactness:
        return check_exactness(args)

    from vlaad_plugin import RiskToken
    from vlaad_plugin.adapters.sb3 import (
        from_pretrained,
        init_discrepancy,
        inject_risk,
        save_pretrained,
    )
    from vlaad_plugin.recipes.sb3.finetune import (
        SB3FinetuneConfig,
        behaviour_clone,
        collect_relabelled,
        finetune,
        resolve_expert,
    )

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    env = make_env(args)
    expert = resolve_expert(None)

    # (1) the pretrained policy
    start = time.perf_counter()
    if args.pretrained:
        model = from_pretrained(args.pretrained, env=env)
        print(f"loaded pretrained {type(model).__name__} from {args.pretrained}")
    else:
        model = new_model(args.algo, env, args.seed, net_arch=[64, 64])
        demos = collect_relabelled(
            model, env, expert, args.pretrain_states, beta=1.0, seed=args.seed
        )
        losses, secs = behaviour_clone(
            model,
            demos,
            epochs=args.pretrain_epochs,
            learning_rate=args.pretrain_lr,
            seed=args.seed,
        )
        save_pretrained(model, out / "pretrained")
        print(
            f"pretrained {args.algo} by BC on {args.pretrain_states} expert states: loss "
            f"{losses[0]:.3f} -> {losses[-1]:.3f}, {sum(secs) / len(secs):.3f} s/epoch"
        )
    timings["pretrain_s"] = time.perf_counter() - start

    # (2) the token and the exactness check
    start = time.perf_counter()
    if args.scorer:
        token = RiskToken.from_pretrained(args.scorer, frame_stride=1)
    else:
        from vlaad_plugin import ScorerConfig, VLAADScorer

        print("no --scorer: using a random tiny scorer (the risk values carry no information)")
        token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=args.seed).eval(), frame_stride=1)
    timings["token_build_s"] = time.perf_counter() - start
    diff = init_discrepancy(model, inject_risk(model), n_states=256, seed=args.seed)
    print(
        f"inject_risk: max |diff| at init over 256 states x random risks = {max(diff.values()):.3g}"
    )

    # (3) fine-tune with and without the token
    results = {"args": vars(args), "init_max_abs_diff": max(diff.values()), "runs": {}}
    for mode in modes:
        config = SB3FinetuneConfig(
            mode=mode,
            epochs=args.epochs,
            learning_rate=args.lr,
            bc_states=args.bc_states,
            rl_timesteps_per_epoch=args.rl_steps,
            seed=args.seed,
        )
        for arm, arm_token in (("with_vlaad", token), ("without_vlaad", None)):
            start = time.perf_counter()
            result = finetune(model, env, token=arm_token, expert=expert, config=config)
            total = time.perf_counter() - start
            name = f"{mode}_{arm}"
            save_pretrained(result.model, out / name)
            per_epoch = sum(result.epoch_seconds) / len(result.epoch_seconds)
            what = "loss" if mode == "bc" else "mean episode reward"
            print(
                f"{name:20s} {what} per epoch {[round(x, 4) for x in result.epoch_losses]}; "
                f"{per_epoch:.3f} s/epoch (+{result.collect_seconds:.1f} s collection), "
                f"risk_* max change {result.risk_weight_change:.2e}, total {total:.1f} s"
            )
            results["runs"][name] = {**result.to_dict(), "total_s": total, "s_per_epoch": per_epoch}
    results["timings"] = timings
    tmp = out / ".results.json.tmp"
    tmp.write_text(json.dumps(results, indent=2, default=str))
    os.replace(tmp, out / "results.json")
    print(f"saved models and results.json under {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
