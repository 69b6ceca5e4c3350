"""Does a fine-tuned TF++ checkpoint respond to its risk input?

Mean predicted target speed over a run's fine-tuning set at risk 0, at risk 1 and at each state's
own oracle risk (overall, and on the states whose oracle risk exceeds 0.3). The lever table's
"the oracle policy responds" figures (README, "Which recipe lever lets a risk input pay off?")
come from::

    ./run python benchmarks/probe_risk_response.py RUN_DIR CHECKPOINT_DIR [CHECKPOINT_DIR ...]
"""

from __future__ import annotations

import argparse

import torch

from vlaad_plugin.adapters.tfpp import from_pretrained
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset

__all__ = ["main"]

HIGH_RISK = 0.3
"""The oracle risk above which a state counts as a near-collision state."""


def main(argv: list[str] | None = None) -> None:
    """Print, per checkpoint, the mean predicted target speed at risk 0, 1 and the oracle's."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a TF++ quick run directory (its policy_data/finetune set)")
    parser.add_argument("checkpoints", nargs="+", help="risk-injected TF++ checkpoint directories")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    data = DrivingDataset.load(f"{args.run}/policy_data/finetune.safetensors")
    oracle, speed = data["oracle_risk"], data["speed"]
    high = oracle > HIGH_RISK
    print(
        f"rows {len(data)}, oracle > {HIGH_RISK}: {int(high.sum())}; expert target speed there "
        f"{data['target_speed'][high].mean():.2f} vs {data['target_speed'][~high].mean():.2f} "
        "elsewhere"
    )
    for name in args.checkpoints:
        policy = from_pretrained(name)
        target = torch.from_numpy(data["target_point"]) if policy.config.use_target_point else None
        risks = {
            "0": torch.zeros(len(data)),
            "1": torch.ones(len(data)),
            "own": torch.from_numpy(oracle),
        }
        out = {}
        with torch.no_grad():
            for key, risk in risks.items():
                pred = policy(
                    torch.from_numpy(data["frames"]),  # (N, S, S, 3)
                    torch.from_numpy(speed),
                    torch.from_numpy(data["command"]),
                    target,
                    risk=risk,
                )
                out[key] = policy.target_speed(pred.speed_logits).numpy()  # (N,)
        print(
            f"{name}: target speed at risk 0 {out['0'].mean():.2f}, risk 1 {out['1'].mean():.2f}; "
            f"oracle > {HIGH_RISK} states: own oracle {out['own'][high].mean():.2f} vs risk 0 "
            f"{out['0'][high].mean():.2f}"
        )


if __name__ == "__main__":
    main()
