"""Pretrain a TF++-style policy, inject the VLAAD risk token, fine-tune 5 epochs, save.

Runs on a fresh machine (CPU, no downloads)::

    ./run python examples/finetune_tfpp.py --out runs/tfpp_example
    ./run python examples/finetune_tfpp.py --scorer runs/scorer   # a trained VLAAD scorer

Steps: (1) expert demonstrations from the privileged expert; (2) behaviour-cloning pre-training
-> ``<out>/pretrained``; (3) DAgger-style states visited by the pretrained policy, labelled by the
expert, plus fresh expert demonstrations -> the fine-tuning set; (4) ``inject_risk`` (checked
identical at init) and 5 epochs at lr 1e-4 with the risk computed causally by a ``RiskToken``
-> ``<out>/finetuned_vlaad``; (5) the same 5 epochs without the token (the "fine-tuned w/o
VLAAD" control) -> ``<out>/finetuned_control``. Prints per-epoch loss and time.

Without ``--scorer`` the token uses a *random* tiny scorer (its risk carries no information); the
pipeline and timings are real, the risk values are not.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from vlaad_plugin.adapters.tfpp import inject_risk
from vlaad_plugin.policies import TFPPConfig
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset
from vlaad_plugin.recipes.tfpp.episodes import (
    EpisodeConfig,
    collect_demonstrations,
    collect_policy_states,
)
from vlaad_plugin.recipes.tfpp.training import BCConfig, finetune, pretrain


def _max_init_diff(base, patched, data: DrivingDataset, rng: np.random.Generator) -> float:
    idx = np.arange(min(len(data), 32))
    args = (
        torch.from_numpy(data["frames"][idx]),
        torch.from_numpy(data["speed"][idx]),
        torch.from_numpy(data["command"][idx]),
    )
    with torch.no_grad():
        ref = base.eval()(*args)
        worst = 0.0
        for risk in (np.zeros(len(idx)), np.ones(len(idx)), rng.random(len(idx))):
            out = patched.eval()(*args, risk=torch.from_numpy(risk.astype(np.float32)))
            worst = max(
                worst,
                float((out.waypoints - ref.waypoints).abs().max()),
                float((out.speed_logits - ref.speed_logits).abs().max()),
            )
    return worst


def exactness_table(seeds: int = 5, batch: int = 8) -> None:
    """Max |patched - original| at init per preset, random weights, risk in {0, 1, U(0, 1)}."""
    from vlaad_plugin.policies import TFPPStylePolicy

    for name in ("tiny", "small", "default"):
        cfg = getattr(TFPPConfig, name)()
        worst = [0.0, 0.0]
        for seed in range(seeds):
            base = TFPPStylePolicy(cfg, seed=seed).eval()
            patched = inject_risk(base).eval()
            g = torch.Generator().manual_seed(seed)
            image = torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), generator=g)
            speed = torch.rand(batch, generator=g) * 35
            command = torch.randint(0, cfg.num_commands, (batch,), generator=g)
            args = (image.to(torch.uint8), speed, command)
            with torch.no_grad():
                ref = base(*args)
                for risk in (torch.zeros(batch), torch.ones(batch), torch.rand(batch, generator=g)):
                    out = patched(*args, risk=risk)
                    worst[0] = max(worst[0], float((out.waypoints - ref.waypoints).abs().max()))
                    worst[1] = max(
                        worst[1], float((out.speed_logits - ref.speed_logits).abs().max())
                    )
        print(
            f"{name}: max |d waypoints| {worst[0]:.2e}, max |d speed logits| {worst[1]:.2e} "
            f"({seeds} seeds x {batch} inputs x 3 risk vectors)"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/tfpp_example"))
    p.add_argument("--scenario", default="highway")
    p.add_argument("--episodes", type=int, default=3, help="expert episodes for pre-training")
    p.add_argument("--dagger-episodes", type=int, default=2)
    p.add_argument("--ticks", type=int, default=120, help="max 20 Hz ticks per episode")
    p.add_argument("--pretrain-epochs", type=int, default=10)
    p.add_argument("--preset", choices=("small", "default", "tiny"), default="small")
    p.add_argument("--scorer", type=Path, default=None, help="VLAADScorer directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workers", type=int, default=1, help="collection worker processes")
    p.add_argument(
        "--exactness", action="store_true", help="only print the init-exactness table and exit"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.exactness:
        exactness_table()
        return 0
    torch.manual_seed(args.seed)
    from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer

    policy_cfg = getattr(TFPPConfig, args.preset)(num_waypoints=8)
    frame = policy_cfg.image_size
    t_all = time.perf_counter()

    print("== 1. expert demonstrations")
    base = dict(scenario=args.scenario, num_waypoints=8, max_ticks=args.ticks, frame_size=frame)
    demos = collect_demonstrations(
        EpisodeConfig(episodes=args.episodes, seed=1000 + args.seed, **base), workers=args.workers
    )
    demos.save(args.out / "data" / "demos.safetensors")

    print("== 2. pre-training (behaviour cloning)")
    train_cfg = BCConfig(seed=args.seed)
    policy, res = pretrain(
        demos, policy_cfg, epochs=args.pretrain_epochs, config=train_cfg, seed=args.seed
    )
    policy.save_pretrained(args.out / "pretrained")

    print("== 3. fine-tuning data: policy states (expert-labelled) + expert demonstrations")
    visited = collect_policy_states(
        policy,
        EpisodeConfig(episodes=args.dagger_episodes, seed=2000 + args.seed, **base),
        workers=args.workers,
    )
    extra = collect_demonstrations(
        EpisodeConfig(episodes=args.dagger_episodes, seed=3000 + args.seed, **base),
        workers=args.workers,
    )
    ft_data = DrivingDataset.concat([visited, extra])
    ft_data.save(args.out / "data" / "finetune.safetensors")

    print("== 4. inject the risk token and fine-tune 5 epochs at lr 1e-4")
    if args.scorer is not None:
        token = RiskToken.from_pretrained(args.scorer, frame_stride=1)
    else:
        print("   (no --scorer: a random tiny scorer; its risk values carry no information)")
        token = RiskToken(VLAADScorer(ScorerConfig.tiny(), seed=args.seed), frame_stride=1)
    patched = inject_risk(policy)
    diff = _max_init_diff(policy, patched, ft_data, np.random.default_rng(args.seed))
    print(f"   max |patched - pretrained| at init over risk in {{0, 1, U(0,1)}}: {diff:.2e}")
    tuned, res_vlaad = finetune(patched, ft_data, epochs=5, lr=1e-4, token=token)
    moved = float(tuned.risk_encoder[2].weight.detach().abs().max())
    print(f"   risk_encoder last layer max |w| after fine-tuning: {moved:.2e} (0 at init)")
    tuned.save_pretrained(args.out / "finetuned_vlaad")

    print("== 5. control: fine-tune 5 epochs at lr 1e-4 without the token")
    control, res_control = finetune(policy, ft_data, epochs=5, lr=1e-4)
    control.save_pretrained(args.out / "finetuned_control")

    summary = {
        "rows": {"demos": len(demos), "finetune": len(ft_data)},
        "pretrain": res.to_dict(),
        "finetune_vlaad": res_vlaad.to_dict(),
        "finetune_control": res_control.to_dict(),
        "max_abs_diff_at_init": diff,
        "preset": args.preset,
        "seed": args.seed,
        "seconds_total": time.perf_counter() - t_all,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    per_epoch = np.mean([h["seconds"] for h in res_vlaad.history])
    print(
        f"done in {summary['seconds_total']:.0f}s: fine-tune {per_epoch:.2f}s/epoch on "
        f"{len(ft_data)} rows; checkpoints in {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
