"""Behaviour cloning of the TF++-style policy under torch DDP (``torchrun``), exact to one process.

```
# one process: the default path, no process group (the same computation as `recipes.tfpp.training.pretrain`)
python -m vlaad_plugin.distributed.ddp_policy --data runs/bc/demos.safetensors --out runs/pre
# the same on 2 processes (gloo); fine-tuning 5 epochs at lr 1e-4 with the risk token
torchrun --standalone --nproc_per_node=2 -m vlaad_plugin.distributed.ddp_policy \\
    --mode finetune --policy runs/pre --token-run runs/scorer --data runs/bc/ft.safetensors \\
    --out runs/ft
```

Why a standard DDP loop would not match one process, and what is done instead:

1. **Rows**: every rank draws the same global batch (``train_bc``'s seeded permutation) and runs
   the forward/backward of rows ``r::W`` of it only.
2. **BatchNorm** (``BatchNorm2d`` in the image encoder, batch statistics in training): per-rank
   statistics would differ from the global batch's. The BatchNorm layers are swapped, for the
   duration of training, for a CPU/gloo *synchronised* BatchNorm (torch's ``SyncBatchNorm`` is
   GPU-only): forward uses the global batch mean / biased variance, backward all-reduces the two
   per-channel sums the input gradient needs, running statistics get the global (unbiased)
   variance. State-dict keys are unchanged; the plain layers are put back afterwards.
3. **Loss normalisation**: L1 mean and the class-weighted cross-entropy mean are normalised by the
   *global* batch (element count, and sum of class weights of the global batch's targets, which
   every rank knows), and multiplied by W because DDP averages the gradients; the sum of the
   ranks' gradients is then the single-process gradient. Gradient clipping and AdamW run on the
   all-reduced gradient, identically on every rank.
4. **Dropout** (0.1 in the decoder): masks are random per row. Each rank draws its own (ranks > 0
   reseeded so masks are independent); the run is then statistically equivalent but not equal to
   one process. With ``dropout=0`` the match is exact up to float rounding.

With ``--token-run``, the causal risk is computed with episodes sharded across ranks and
gathered (every rank then holds the full ``(N,)`` risk).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vlaad_plugin._io import atomic_write
from vlaad_plugin.distributed.ddp import DistContext, all_gather_bytes, init_distributed
from vlaad_plugin.policies.tfpp import TFPPConfig, TFPPStylePolicy
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.recipes.tfpp import training as bc
from vlaad_plugin.recipes.tfpp.dataset import DrivingDataset, compute_risk, stored_every
from vlaad_plugin.recipes.tfpp.training import BCConfig
from vlaad_plugin.token import RiskToken

__all__ = [
    "SyncBatchNorm2dCPU",
    "RowShardedDDP",
    "load_dataset",
    "sharded_risk",
    "train_policy_ddp",
    "add_arguments",
    "run",
    "main",
]


# ----------------------------------------------------------------------- synchronised BatchNorm


def _all_reduce(t: torch.Tensor, group) -> torch.Tensor:
    import torch.distributed as dist

    dist.all_reduce(t, group=group)
    return t


class _SyncBNFunction(torch.autograd.Function):
    """Batch norm over the union of all ranks' rows (x: (N, C, H, W), stats per channel)."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps: float, group):
        dims = (0, 2, 3)
        count = torch.tensor([float(x.shape[0] * x.shape[2] * x.shape[3])], dtype=x.dtype)
        s = torch.cat([count, x.sum(dims)])  # (1 + C,)
        s = _all_reduce(s, group)
        n = s[0]
        mean = s[1:] / n  # (C,)
        centred = x - mean[None, :, None, None]
        sq = _all_reduce(centred.pow(2).sum(dims), group)  # (C,)
        var = sq / n  # biased, as BatchNorm normalises with
        invstd = torch.rsqrt(var + eps)  # (C,)
        xhat = centred * invstd[None, :, None, None]  # (N, C, H, W)
        ctx.save_for_backward(xhat, invstd, weight, n)
        ctx.group = group
        out = xhat * weight[None, :, None, None] + bias[None, :, None, None]
        var_unbiased = var * (n / torch.clamp(n - 1, min=1))
        ctx.mark_non_differentiable(mean, var_unbiased)
        return out, mean, var_unbiased

    @staticmethod
    def backward(ctx, grad_out, _g_mean, _g_var):
        xhat, invstd, weight, n = ctx.saved_tensors
        dims = (0, 2, 3)
        g = grad_out * weight[None, :, None, None]  # (N, C, H, W)
        sums = torch.cat([g.sum(dims), (g * xhat).sum(dims)])  # (2C,)
        sums = _all_reduce(sums, ctx.group) / n
        c = weight.shape[0]
        mean_g, mean_gx = sums[:c], sums[c:]
        dx = invstd[None, :, None, None] * (
            g - mean_g[None, :, None, None] - xhat * mean_gx[None, :, None, None]
        )
        return dx, (grad_out * xhat).sum(dims), grad_out.sum(dims), None, None


class SyncBatchNorm2dCPU(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training statistics span all ranks of a gloo process group.

    Same parameters, buffers and state-dict keys as the layer it replaces; in eval mode (or
    without a group) it is a plain ``BatchNorm2d``.
    """

    group: Any = None

    @classmethod
    def from_batchnorm(cls, bn: nn.BatchNorm2d, group) -> SyncBatchNorm2dCPU:
        if not (bn.affine and bn.track_running_stats):
            raise ValueError(
                "expected a BatchNorm2d with affine=True and track_running_stats=True, got "
                f"affine={bn.affine}, track_running_stats={bn.track_running_stats}"
            )
        new = cls.__new__(cls)
        nn.Module.__init__(new)
        new.num_features, new.eps, new.momentum = bn.num_features, bn.eps, bn.momentum
        new.affine, new.track_running_stats = bn.affine, bn.track_running_stats
        new.weight, new.bias = bn.weight, bn.bias  # the same Parameter objects
        new.register_buffer("running_mean", bn.running_mean)
        new.register_buffer("running_var", bn.running_var)
        new.register_buffer("num_batches_tracked", bn.num_batches_tracked)
        new.group = group
        new.train(bn.training)
        return new

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.group is None:
            return super().forward(x)
        if x.ndim != 4:
            raise ValueError(f"expected (N, C, H, W) input, got shape {tuple(x.shape)}")
        self.num_batches_tracked.add_(1)
        m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
        out, mean, var_unbiased = _SyncBNFunction.apply(
            x, self.weight, self.bias, self.eps, self.group
        )
        with torch.no_grad():
            self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
            self.running_var.mul_(1 - m).add_(var_unbiased.detach(), alpha=m)
        return out


def _swap_batchnorm(module: nn.Module, group) -> list[tuple[nn.Module, str, nn.Module]]:
    """Replace every ``BatchNorm2d`` below ``module``; returns what to put back."""
    swapped = []
    for parent in list(module.modules()):
        for name, child in list(parent._modules.items()):
            if type(child) is nn.BatchNorm2d:
                parent._modules[name] = SyncBatchNorm2dCPU.from_batchnorm(child, group)
                swapped.append((parent, name, child))
    return swapped


# -------------------------------------------------------------------------------- train_bc hooks


class RowShardedDDP:
    """``train_bc(parallel=...)`` hooks: rows ``r::W`` of each global batch, exact global loss.

    Args:
        ctx: from `vlaad_plugin.distributed.ddp.init_distributed` (must be distributed).
        dropout_seed: base seed for ranks > 0's dropout masks (rank 0 keeps its stream).
    """

    def __init__(self, ctx: DistContext, dropout_seed: int = 0) -> None:
        if not ctx.distributed:
            raise ValueError("RowShardedDDP expected a distributed DistContext, got one process "
                             "(use parallel=None: plain train_bc)")  # fmt: skip
        self.ctx = ctx
        self.dropout_seed = dropout_seed
        self._swapped: list[tuple[nn.Module, str, nn.Module]] = []
        self._bn_group = None

    def setup(self, policy: nn.Module) -> nn.Module:
        import torch.distributed as dist
        from torch.nn.parallel import DistributedDataParallel as DDP

        self._bn_group = dist.new_group(backend="gloo")  # BN collectives apart from DDP's
        self._swapped = _swap_batchnorm(policy, self._bn_group)
        if self.ctx.rank > 0 and getattr(policy.config, "dropout", 0.0) > 0:
            torch.manual_seed(self.dropout_seed * 1_000_003 + self.ctx.rank)
        # broadcast_buffers=False: the synchronised BN keeps every rank's buffers equal already.
        return DDP(policy, broadcast_buffers=False)

    def rows(self, idx: np.ndarray) -> np.ndarray:
        if len(idx) < self.ctx.world_size:
            raise ValueError(
                f"a global batch of {len(idx)} rows cannot feed {self.ctx.world_size} ranks "
                "(choose batch_size and dataset size so every batch has >= world_size rows)"
            )
        return idx[self.ctx.rank :: self.ctx.world_size]

    def loss(self, policy, out, waypoints, speed_class, idx, rows):
        """The single-process loss on the global batch ``idx``, restricted to ``rows``, times W."""
        import torch.distributed as dist

        c = policy.config
        dev = out.waypoints.device
        waypoints = torch.as_tensor(waypoints, dtype=torch.float32, device=dev)
        w = policy.speed_class_weight_values  # (C,)
        cls_rows = torch.as_tensor(speed_class[rows], device=dev).long()  # (b_r,)
        cls_all = torch.as_tensor(speed_class[idx], device=dev).long()  # (B,)
        l1_sum = F.l1_loss(out.waypoints, waypoints, reduction="sum")
        ce_sum = F.cross_entropy(out.speed_logits, cls_rows, weight=w, reduction="sum")
        l1 = l1_sum / float(len(idx) * out.waypoints.shape[1] * out.waypoints.shape[2])
        ce = ce_sum / w[cls_all].sum()
        total = c.waypoint_loss_weight * l1 + c.speed_loss_weight * ce
        parts = torch.stack([l1.detach(), ce.detach()])
        dist.all_reduce(parts)
        l1_g, ce_g = float(parts[0]), float(parts[1])
        loss_g = c.waypoint_loss_weight * l1_g + c.speed_loss_weight * ce_g
        return total * self.ctx.world_size, {"loss": loss_g, "l1": l1_g, "ce": ce_g}

    def teardown(self, policy: nn.Module) -> None:
        for parent, name, original in reversed(self._swapped):
            parent._modules[name] = original  # shares the trained parameters and buffers
        self._swapped = []


# ----------------------------------------------------------------------------------- data, risk


def load_dataset(path: str | Path):
    """A saved `DrivingDataset`: the ``.safetensors`` file, or a folder holding exactly one."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("*.safetensors"))
        if len(found) != 1:
            raise ValueError(
                f"--data {path}: expected a folder with exactly one .safetensors dataset, got "
                f"{[p.name for p in found]} (pass the file itself)"
            )
        path = found[0]
    if not path.is_file():
        raise FileNotFoundError(f"--data: expected a DrivingDataset .safetensors file, got {path}")
    return DrivingDataset.load(path)


def sharded_risk(data, token, ctx: DistContext) -> np.ndarray:
    """`recipes.tfpp.dataset.compute_risk`, episodes ``r::W`` on rank r, gathered: (N,) float32 on every rank.

    Values equal a single process's up to float rounding of differently batched streams.
    """
    if not ctx.distributed:
        return compute_risk(data, token)
    episodes = data.episodes()
    mine = [episodes[i] for i in range(ctx.rank, len(episodes), ctx.world_size)]
    rows = np.concatenate(mine) if mine else np.zeros(0, dtype=np.int64)
    risk = compute_risk(data.subset(rows), token) if rows.size else np.zeros(0, np.float32)
    payload = rows.astype(np.int64).tobytes() + risk.astype(np.float32).tobytes()
    full = np.full(len(data), np.nan, dtype=np.float32)
    for part in all_gather_bytes(ctx, payload):
        k = len(part) // 12
        idx = np.frombuffer(part[: 8 * k], dtype=np.int64)
        full[idx] = np.frombuffer(part[8 * k :], dtype=np.float32)
    if np.isnan(full).any():
        raise RuntimeError("sharded risk: the ranks' episodes do not cover every row")
    return full


# ---------------------------------------------------------------------------------- entry point


def train_policy_ddp(
    data,
    out_dir: str | Path,
    *,
    mode: str = "pretrain",
    policy_dir: str | Path | None = None,
    token_run: str | Path | None = None,
    policy_config=None,
    epochs: int | None = None,
    lr: float | None = None,
    config=None,
    seed: int = 0,
    ctx: DistContext | None = None,
    log=print,
):
    """Pretrain or fine-tune a TF++-style policy on as many processes as torchrun started.

    Args:
        data: a `DrivingDataset`.
        out_dir: written by rank 0 with ``save_pretrained`` (+ ``ddp_policy.json``).
        mode: ``"pretrain"`` (fresh policy, `recipes.tfpp.training.pretrain`) or ``"finetune"``
            (`recipes.tfpp.training.finetune` of ``policy_dir``: 5 epochs, lr 1e-4 by default).
        policy_dir: the pretrained checkpoint (finetune).
        token_run: a scorer directory for the risk token (finetune with VLAAD); None: the
            w/o-VLAAD control.
        policy_config: `TFPPConfig` for pretraining (default: from the frames' size).
        epochs, lr: defaults 30 / config's lr (pretrain), 5 / 1e-4 (finetune).
        config: `recipes.tfpp.training.BCConfig` (pretrain default ``BCConfig(seed=seed)``; finetune
            default: the checkpoint's recorded one).
        seed: policy-initialisation / shuffling seed (pretrain); finetune seeds torch with it
            before the risk branch is initialised.
        ctx: from `init_distributed` (default: read torchrun's environment).
        log: per-epoch line sink on rank 0 (None: silent); other ranks are silent.

    Returns:
        ``(policy, TrainResult)``; with one process exactly `pretrain` / `finetune`.
    """
    if mode not in ("pretrain", "finetune"):
        raise ValueError(f"mode: expected 'pretrain' or 'finetune', got {mode!r}")
    ctx = ctx or init_distributed()
    if not ctx.is_main:
        log = None
    parallel = RowShardedDDP(ctx, dropout_seed=seed) if ctx.distributed else None
    t0 = time.perf_counter()
    t_risk = 0.0
    if mode == "pretrain":
        if policy_dir is not None or token_run is not None:
            raise ValueError("--policy/--token-run are for --mode finetune, got mode pretrain")
        policy, result = bc.pretrain(data, policy_config, epochs=30 if epochs is None else epochs,
                                     config=config, seed=seed, log=log,
                                     parallel=parallel)  # fmt: skip
    else:
        if policy_dir is None:
            raise ValueError("mode finetune: expected --policy (the pretrained checkpoint)")
        policy = TFPPStylePolicy.from_pretrained(policy_dir)
        risk = None
        if token_run is not None:
            # A token stepped once per stored row sees the closed loop's frames.
            stride = DEFAULT_RATES.frame_stride
            every = stored_every(data.meta) or stride
            token = RiskToken.from_pretrained(token_run, frame_stride=max(1, stride // every))
            t_risk = time.perf_counter()
            risk = sharded_risk(data, token, ctx)
            t_risk = time.perf_counter() - t_risk
        torch.manual_seed(seed)  # the fresh risk_* parameters (DDP then broadcasts rank 0's)
        policy, result = bc.finetune(policy, data, epochs=5 if epochs is None else epochs,
                                     lr=1e-4 if lr is None else lr, risk=risk, config=config,
                                     log=log, parallel=parallel)  # fmt: skip
    seconds = time.perf_counter() - t0
    if ctx.is_main:
        meta = dict(policy.metadata)
        meta["ddp"] = {"world_size": ctx.world_size, "backend": ctx.backend}
        policy.metadata = meta
        out = policy.save_pretrained(out_dir)
        info = {
            "argv": sys.argv,
            "mode": mode,
            "world_size": ctx.world_size,
            "backend": ctx.backend,
            "rows": len(data),
            "steps": result.steps,
            "history": result.history,
            "timings_s": {"risk": t_risk, "total": seconds},
            "threads_per_process": torch.get_num_threads(),
            "torch": torch.__version__,
        }
        text = json.dumps(info, indent=2, default=str) + "\n"
        atomic_write(out / "ddp_policy.json", lambda p: p.write_text(text))
    ctx.barrier()
    return policy, result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the DDP behaviour-cloning trainer."""
    parser.add_argument("--data", required=True, type=Path,
                        help="saved DrivingDataset (.safetensors, or a folder with one)")  # fmt: skip
    parser.add_argument("--out", required=True, type=Path, help="policy directory to write")
    parser.add_argument("--mode", choices=("pretrain", "finetune"), default="pretrain")
    parser.add_argument("--policy", type=Path, default=None, help="pretrained policy (finetune)")
    parser.add_argument("--token-run", type=Path, default=None,
                        help="scorer dir for the risk token (finetune with VLAAD)")  # fmt: skip
    parser.add_argument("--preset", choices=("tiny", "small", "default"), default="default",
                        help="TFPPConfig preset for pretraining")  # fmt: skip
    parser.add_argument("--dropout", type=float, default=None,
                        help="decoder dropout for pretraining (preset default 0.1; 0: exact DDP)")  # fmt: skip
    parser.add_argument("--epochs", type=int, default=None, help="default 30 pretrain, 5 finetune")
    parser.add_argument(
        "--lr", type=float, default=None, help="default 3e-4 pretrain, 1e-4 finetune"
    )
    parser.add_argument("--batch-size", type=int, default=None,
                        help="GLOBAL batch (default 32; finetune: the checkpoint's)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", choices=("gloo",), default="gloo")


def run(args: argparse.Namespace) -> int:
    """Entry point (``python -m vlaad_plugin.distributed.ddp_policy`` / ``torchrun -m ...``)."""
    data = load_dataset(args.data)
    ctx = init_distributed(args.backend)
    try:
        policy_config = None
        config = None
        if args.mode == "pretrain":
            size, wps = int(data["frames"].shape[1]), int(data["waypoints"].shape[1])
            extra = {"image_size": size, "num_waypoints": wps}
            if args.dropout is not None:
                extra["dropout"] = args.dropout
            policy_config = getattr(TFPPConfig, args.preset)(**extra)
            config = BCConfig(seed=args.seed, **({"lr": args.lr} if args.lr else {}),
                                 **({"batch_size": args.batch_size} if args.batch_size else {}))  # fmt: skip
        elif args.batch_size is not None:
            rec = TFPPStylePolicy.from_pretrained(args.policy).metadata.get("train_config")
            base = BCConfig.from_dict(rec) if rec else BCConfig()
            config = base.replace(batch_size=args.batch_size)
        policy, result = train_policy_ddp(
            data, args.out, mode=args.mode, policy_dir=args.policy, token_run=args.token_run,
            policy_config=policy_config, epochs=args.epochs,
            lr=args.lr if args.mode == "finetune" else None, config=config, seed=args.seed,
            ctx=ctx,
        )  # fmt: skip
        if ctx.is_main:
            print(json.dumps({"out": str(args.out), "world_size": ctx.world_size,
                              "steps": result.steps}))  # fmt: skip
    finally:
        if ctx.distributed:
            import torch.distributed as dist

            dist.destroy_process_group()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m vlaad_plugin.distributed.ddp_policy",
        description="behaviour-clone a TF++-style policy under torch DDP (torchrun for >1 process)",
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
