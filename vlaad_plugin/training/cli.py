"""`vlaad train` and `vlaad evaluate`.

```
vlaad train --manifest FILE --out RUN_DIR [--mil | --no-mil] [--backbone DIR] [--epochs N] [--seed S]
            [--variants full,no_mil,anticipation,...] [--main anticipation] [--horizon S]
vlaad evaluate --run RUN_DIR|SHIPPED_NAME --manifest FILE [--split held-out|train|val|test|all]
               [--out DIR] [--no-streaming]
```

``--run highway-embedded`` (a shipped scorer, `vlaad_plugin.pretrained`) evaluates the scorer that
ships with the package: its run directory is copied to ``--out`` (default ``./<name>-eval``; the
installed copy is never written) and evaluated there. ``--backbone highway-embedded`` trains heads
on its frozen backbone.

Both run every head causally over the manifest's whole validation and test episodes unless
``--no-streaming`` (AP, mTTA, false alarms per minute: `vlaad_plugin.training.streaming`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from vlaad_plugin import pretrained
from vlaad_plugin.config import WIDE_FRAME_RULES, ScorerConfig

__all__ = [
    "add_train_arguments",
    "run_train",
    "add_evaluate_arguments",
    "run_evaluate",
    "evaluation_dir",
    "streaming_report_split",
]


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--manifest", required=True, type=Path, help="clip manifest (JSONL)")
    parser.add_argument("--out", required=True, type=Path, help="run directory to write")
    mil = parser.add_mutually_exclusive_group()
    mil.add_argument(
        "--mil",
        dest="mil",
        action="store_true",
        default=True,
        help="main scorer is VLAAD-MIL (default)",
    )
    mil.add_argument(
        "--no-mil", dest="mil", action="store_false", help="main scorer is clip-level VLAAD"
    )
    parser.add_argument(
        "--backbone",
        type=Path,
        default=None,
        help="local X-CLIP checkpoint, VLAAD scorer dir or shipped scorer name (frozen); "
        "default: train the offline default backbone on the training split first",
    )
    parser.add_argument(
        "--train-backbone",
        action="store_true",
        help="also train the --backbone checkpoint (frozen otherwise)",
    )
    parser.add_argument(
        "--backbone-steps",
        type=int,
        default=150,
        help="budget of backbone training in optimiser steps (default 150)",
    )
    parser.add_argument("--backbone-batch", type=int, default=8, help="clips per backbone step")
    parser.add_argument("--epochs", type=int, default=50, help="head-training epochs (paper: 50)")
    parser.add_argument("--batch-size", type=int, default=256, help="head batch (paper: 256)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam lr (paper: 1e-3)")
    parser.add_argument("--weight-decay", type=float, default=1e-4, help="Adam weight decay")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--seeds", type=int, default=5, help="number of head seeds (paper: 5)")
    parser.add_argument(
        "--variants",
        default="zero_shot,no_text,no_adapter,no_mil,full",
        help="comma-separated rows of the table to train (also: anticipation, anticipation_mil)",
    )
    parser.add_argument(
        "--main",
        default=None,
        help="the variant saved as the run's scorer (default: full, or no_mil with --no-mil)",
    )
    parser.add_argument(
        "--after-impact",
        choices=("ignore", "positive"),
        default="ignore",
        help="anticipation rows: windows ending at / after the collision (default: left out)",
    )
    parser.add_argument(
        "--backbone-objective",
        # = backbone_training.BACKBONE_OBJECTIVES (not imported: it loads torch; `--help` stays
        # instant); tests/test_train_cli.py checks that the two agree.
        choices=("detect", "anticipate", "causal", "oracle"),
        default="detect",
        help="positive snippet of the backbone training: containing the collision (detect, the "
        "paper's), ending within the horizon before it (anticipate), or causal: the token's own "
        "windows over whole training episodes, positive iff a collision follows within the "
        "horizon, balanced; oracle: the same windows regressed to the privileged oracle risk "
        "recorded by `vlaad collect --record-oracle` (a training signal only)",
    )
    parser.add_argument(
        "--balance-agents",
        action="store_true",
        help="subsample normal clips so the driving agent does not predict the label",
    )
    parser.add_argument(
        "--collision-types",
        default=None,
        help="comma list of infraction types (vehicle, pedestrian, layout, offroad): learn only "
        "from those collision clips (e.g. vehicle,pedestrian,layout: the contacts braking can "
        "prevent); default all",
    )
    parser.add_argument(
        "--preset",
        choices=("embedded", "tiny"),
        default="embedded",
        help="architecture of the default backbone (tiny: tests / smoke runs)",
    )
    parser.add_argument(
        "--wide-frames",
        choices=WIDE_FRAME_RULES,
        default=None,
        help="how a non-square frame becomes the square model input: letterbox (resized, padded "
        "black) or fold (a wide strip cut in pieces stacked top to bottom, then letterboxed: a "
        "150x600 stock highway-env frame fills the whole input); default letterbox; a VLAAD "
        "scorer given as --backbone keeps its own rule",
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="embedding cache (default: .vlaad-cache beside the manifest)",
    )
    parser.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip unreadable clips / bad manifest lines (counted) instead of failing",
    )
    _add_streaming_arguments(parser)
    parser.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def streaming_report_split(split: str) -> str:
    """The episodes `vlaad evaluate --split SPLIT` reports its streaming metrics on: that split,
    or the test episodes for ``held-out`` and ``all``."""
    return {"held-out": "test", "all": "test"}.get(split, split)


def _add_streaming_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--horizon",
        type=float,
        default=None,
        help="H in seconds: a window is positive iff a collision follows within H (anticipation "
        "rows and streaming metrics; default: from the data, at most 2 s)",
    )
    parser.add_argument(
        "--no-streaming",
        action="store_true",
        help="skip the streaming evaluation over whole validation / test episodes",
    )
    parser.add_argument(
        "--threshold-rule",
        choices=("youden", "recall"),
        default="youden",
        help="streaming thresholds on validation episodes: Youden's J over windows, or the "
        "highest threshold warning 80%% of the collisions",
    )


def _streaming_config(args: argparse.Namespace, report_split: str = "test"):
    from vlaad_plugin.training.streaming_eval import StreamingConfig  # torch: as in run_train

    if args.no_streaming:
        return None
    return StreamingConfig(horizon_s=args.horizon, rule=args.threshold_rule,
                           report_split=report_split)  # fmt: skip


def _setup_threads(n: int | None) -> None:
    if n is not None:
        import torch  # import-time cost (~1 s): `vlaad train --help` stays instant

        torch.set_num_threads(max(1, n))


def _print_summary(run_dir: Path, streaming: bool = False) -> None:
    print((run_dir / "table.md").read_text())
    if streaming and (run_dir / "streaming.md").is_file():
        print((run_dir / "streaming.md").read_text())
    print(f"run directory: {run_dir}")


def _shipped_or_path(path: Path | None) -> Path | None:
    """A shipped scorer's installed directory for its name; any other value unchanged."""
    if path is not None and pretrained.shipped_name(path):
        return pretrained.resolve(path)
    return path


def _collision_types(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(t.strip() for t in text.split(",") if t.strip())


def run_train(args: argparse.Namespace) -> int:
    # Import-time cost (torch + transformers, ~2 s): loaded when training runs, not for --help.
    from vlaad_plugin.training import BackboneTrainConfig, TrainConfig, train_scorer
    from vlaad_plugin.training.anticipation import AnticipationConfig

    _setup_threads(args.threads)
    try:
        rule = {} if args.wide_frames is None else {"wide_frames": args.wide_frames}
        if args.preset == "tiny":
            preset = ScorerConfig.tiny(text_encoder="minilm", **rule)
        else:
            preset = ScorerConfig.embedded(**rule) if rule else None
        run_dir = train_scorer(
            args.manifest,
            args.out,
            mil=args.mil,
            backbone=_shipped_or_path(args.backbone),
            train_backbone_too=args.train_backbone,
            epochs=args.epochs,
            seed=args.seed,
            n_seeds=args.seeds,
            variants=tuple(v.strip() for v in args.variants.split(",") if v.strip()),
            scorer_config=preset,
            train_config=TrainConfig(
                batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay
            ),
            backbone_config=BackboneTrainConfig(
                steps=args.backbone_steps,
                batch_clips=args.backbone_batch,
                objective=args.backbone_objective,
                **({"horizon_s": args.horizon} if args.horizon else {}),
            ),
            cache_dir=args.cache_dir,
            skip_bad=args.skip_bad,
            plots=not args.no_plots,
            progress=not args.quiet,
            main=args.main,
            anticipation=AnticipationConfig(horizon_s=args.horizon, after_impact=args.after_impact),
            streaming=_streaming_config(args),
            balance_agents=args.balance_agents,
            collision_types=_collision_types(args.collision_types),
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad train: error: {err}", file=sys.stderr)
        return 2
    _print_summary(run_dir, not args.no_streaming)
    return 0


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--run",
        required=True,
        type=Path,
        help="run directory of `vlaad train`, or a shipped scorer's name "
        f"({', '.join(pretrained.names()) or 'none shipped'})",
    )
    parser.add_argument("--manifest", required=True, type=Path, help="clip manifest (JSONL)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="copy the run here and write the evaluation into the copy (default: the run "
        "directory itself; for a shipped name ./<name>-eval)",
    )
    parser.add_argument(
        "--split",
        default="held-out",
        choices=("held-out", "train", "val", "test", "all"),
        help="clips to evaluate (held-out: test, or val when there is no test)",
    )
    parser.add_argument("--cache-dir", type=Path, default=None, help="embedding cache folder")
    parser.add_argument("--skip-bad", action="store_true", help="skip unreadable clips")
    _add_streaming_arguments(parser)
    parser.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run_evaluate(args: argparse.Namespace) -> int:
    from vlaad_plugin.training import evaluate_run  # import-time cost, as in run_train

    _setup_threads(args.threads)
    try:
        run_dir = evaluation_dir(args.run, args.out)
        metrics = evaluate_run(
            run_dir,
            args.manifest,
            split=args.split,
            cache_dir=args.cache_dir,
            skip_bad=args.skip_bad,
            plots=not args.no_plots,
            progress=not args.quiet,
            streaming=_streaming_config(args, streaming_report_split(args.split)),
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad evaluate: error: {err}", file=sys.stderr)
        return 2
    _print_summary(run_dir, not args.no_streaming)
    keys = ("auc", "f1", "accuracy", "threshold", "split", "n_clips")
    print(json.dumps({k: metrics[k] for k in keys}))
    return 0


def evaluation_dir(run: Path, out: Path | None) -> Path:
    """Where `vlaad evaluate` writes: ``run`` itself, or a copy of it at ``out`` (a shipped
    scorer is always copied, by default to ``./<name>-eval``: its installed folder stays as
    shipped)."""
    name = pretrained.shipped_name(run)
    source = pretrained.resolve(run)
    if out is None and name is None:
        return source
    target = Path(out) if out is not None else Path(f"{name}-eval")
    if target.resolve() != source.resolve():
        shutil.copytree(source, target, dirs_exist_ok=True, copy_function=shutil.copyfile)
        for path in (target, *target.rglob("*")):  # an installed tree may be read-only
            path.chmod(path.stat().st_mode | 0o200)
    return target
