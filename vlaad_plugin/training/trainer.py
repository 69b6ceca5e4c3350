"""`train_scorer`: one training run end to end, and `evaluate_run` / `export_variant` on its output.

```python
from vlaad_plugin.training import train_scorer, evaluate_run
run_dir = train_scorer("runs/quick/manifest.jsonl", "runs/scorer", mil=True, epochs=50, seed=0)
metrics = evaluate_run(run_dir, "runs/quick/manifest.jsonl")     # dict: auc, f1, accuracy, ...
```

A run: build the scorer (`build_scorer`), embed the captions, train the offline default backbone
when there is no checkpoint (`backbone_training`), cache the frozen embeddings (`cache`), train
every variant's heads over the seeds (`heads`), save the main scorer, then evaluate and write
``metrics.json`` / ``table.md`` / plots (`outputs`) and ``run.json``. `ParallelHooks` runs the same
function data-parallel (`vlaad_plugin.distributed.ddp` builds them from its process group).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import transformers
from tqdm.auto import tqdm

from vlaad_plugin._version import __version__
from vlaad_plugin.backbone import MiniLMTextEncoder, XCLIPTextEncoder
from vlaad_plugin.config import ScorerConfig
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.training.anticipation import AnticipationConfig, train_anticipation_variants
from vlaad_plugin.training.backbone_training import BackboneTrainConfig, train_backbone
from vlaad_plugin.training.balance import agent_confound, balance_by_agent, keep_collision_types
from vlaad_plugin.training.cache import (
    CachedEmbeddings,
    LoadedManifest,
    caption_cache,
    embedding_cache,
    load_manifest,
)
from vlaad_plugin.training.frame_stats import training_frame_stats
from vlaad_plugin.training.heads import (
    ALL_VARIANTS,
    ANTICIPATION_VARIANTS,
    PAPER_VARIANTS,
    ROW_NAMES,
    VARIANTS,
    ZERO_SHOT_PROMPT,
    HeadData,
    HeadResult,
    TrainConfig,
    align_data,
    load_heads,
    make_head,
    save_head,
    split_indices,
    train_heads,
    zero_shot_head,
)
from vlaad_plugin.training.outputs import write_json, write_outputs
from vlaad_plugin.training.streaming_eval import (
    StreamingConfig,
    resolve_horizon,
    run_streaming,
    write_streaming,
)

__all__ = [
    "ParallelHooks",
    "build_scorer",
    "evaluate_run",
    "export_variant",
    "save_final_scorer",
    "text_encoder",
    "train_scorer",
]


def _no_barrier() -> None:
    """One process: nothing to wait for."""


@dataclass(frozen=True)
class ParallelHooks:
    """How `train_scorer` runs on several processes; the defaults are the one-process run.

    `vlaad_plugin.distributed.ddp.train_scorer_ddp` builds these from its process group.

    Attributes:
        is_main: this process writes the run directory (rank 0).
        barrier: waits for every process (rank 0 caches the captions first, the others then read
            the cache file).
        embedding_cache: ``(scorer, manifest, cache_dir, *, skip_bad, progress) ->
            CachedEmbeddings``; DDP embeds one shard of the clips per rank.
        heads_parallel: `train_heads`'s ``parallel=`` hook (None: one process).
        provenance: extra provenance of the saved scorer (e.g. ``world_size``).
    """

    is_main: bool = True
    barrier: Callable[[], None] = _no_barrier
    embedding_cache: Callable[..., CachedEmbeddings] = embedding_cache
    heads_parallel: Callable | None = None
    provenance: Mapping[str, Any] = field(default_factory=dict)


def _versions() -> dict[str, str]:
    return {
        "vlaad_plugin": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def text_encoder(config, backbone_dir: Path | None):
    """(encoder id, encode fn) for the scorer's caption space; (None, None) when there is none.

    The encoder loads on the first call of ``encode`` (a cache hit never loads it).
    """
    if config.text_encoder == "minilm":
        holder: dict[str, Any] = {}

        def encode(texts: list[str]) -> torch.Tensor:
            if "enc" not in holder:
                holder["enc"] = MiniLMTextEncoder()
            return holder["enc"].encode(texts)

        return "minilm-all-MiniLM-L6-v2", encode
    if backbone_dir is None or not (backbone_dir / "config.json").is_file():
        return None, None
    raw = json.loads((backbone_dir / "config.json").read_text())
    if raw.get("model_type") != "xclip":
        return None, None
    holder = {}

    def encode_x(texts: list[str]) -> torch.Tensor:
        if "enc" not in holder:
            holder["enc"] = XCLIPTextEncoder.from_pretrained(backbone_dir)
        return holder["enc"].encode(texts)

    return f"xclip-text:{backbone_dir.resolve()}", encode_x


def build_scorer(backbone: str | os.PathLike | None, config, seed: int):
    """(scorer, backbone dir or None, needs backbone training) for ``--backbone``.

    None builds the offline default backbone (``config`` or `ScorerConfig.embedded()`), which then
    needs training; a path is an X-CLIP checkpoint or a VLAAD scorer directory, used frozen.
    """
    if backbone is None:
        cfg = config or ScorerConfig.embedded()
        return VLAADScorer(cfg, seed=seed), None, True
    path = Path(backbone)
    if not (path / "config.json").is_file():
        raise ValueError(
            f"--backbone {path}: expected a local X-CLIP checkpoint or a VLAAD scorer directory "
            "(a folder with config.json)"
        )
    raw = json.loads((path / "config.json").read_text())
    if raw.get("model_type") == "xclip":
        overrides = (
            {}
            if config is None
            else {"text_encoder": config.text_encoder, "wide_frames": config.wide_frames}
        )
        return VLAADScorer.from_xclip(path, seed=seed, **overrides), path, False
    if raw.get("format") == "vlaad-scorer":
        scorer = VLAADScorer.from_pretrained(path)
        if config is not None and config.wide_frames != scorer.config.wide_frames:
            raise ValueError(
                f"--backbone {path}: its frozen backbone was trained on {scorer.config.wide_frames!r}"
                f" frames, the config asks for {config.wide_frames!r} (--wide-frames); a scorer "
                "backbone keeps its own rule"
            )
        src = scorer.provenance.get("backbone")
        return scorer, Path(src) if src else None, False
    raise ValueError(
        f"--backbone {path}: config.json is neither an X-CLIP checkpoint (model_type 'xclip') "
        f"nor a VLAAD scorer (format 'vlaad-scorer'); got keys {sorted(raw)[:8]}"
    )


def save_final_scorer(
    run_dir: Path,
    scorer,
    results,
    main_variant: str,
    seed: int,
    manifest,
    cache,
    tcfg,
    *,
    backbone: str | None,
    backbone_trained: bool,
    **extra_provenance: Any,
):
    """Save the run's scorer (the main variant's heads at ``seed``) with its provenance at
    ``run_dir``, plus every trained head under ``run_dir/heads``; return the scorer."""
    main = next(r for r in results if r.variant == main_variant and r.seed == seed)
    final = make_head(scorer, main.use_adapter, seed)
    final.load_state_dict({**final.state_dict(), **main.state})
    final.threshold = main.threshold
    final.provenance = {
        "manifest": str(Path(manifest).resolve()),
        "manifest_hash": cache.path.name,
        "variant": main_variant,
        "mil": main.mil,
        "seed": seed,
        "epochs": tcfg.epochs,
        "backbone": backbone,
        "backbone_trained": backbone_trained,
        **extra_provenance,
    }
    final.frame_stats = training_frame_stats(manifest, cache)  # RiskToken's camera check
    final.save_pretrained(run_dir)
    for res in results:
        save_head(run_dir, res)
    return final


def _main_variants(
    variants: tuple[str, ...], mil: bool, main: str | None = None
) -> tuple[tuple[str, ...], str]:
    """(the variants to run in table order, with the main one; the main variant)."""
    unknown = sorted(set(variants) - set(ALL_VARIANTS))
    if unknown or not variants:
        raise ValueError(f"unknown variants {unknown}; valid: {list(ALL_VARIANTS)}")
    trainable = [v for v in ALL_VARIANTS if v != "zero_shot"]
    if main is not None and main not in trainable:
        raise ValueError(f"main: expected one of {trainable}, got {main!r}")
    main_variant = main or ("full" if mil else "no_mil")
    return tuple(v for v in ALL_VARIANTS if v in set(variants) | {main_variant}), main_variant


def _captions(man: LoadedManifest, enc_id, encode, cache_dir: Path, hooks: ParallelHooks):
    """Caption embeddings of every record (None without a text encoder); the main process
    encodes and caches them first, the others then read its cache file."""
    if not encode:
        return None
    texts = [r.caption for r in man.records]
    captions = caption_cache(texts, enc_id, encode, cache_dir) if hooks.is_main else None
    hooks.barrier()
    if not hooks.is_main:
        captions = caption_cache(texts, enc_id, encode, cache_dir)
    return captions


def _zero_shot(scorer, enc_id, encode, cache_dir: Path, data: HeadData, splits):
    """(the zero-shot result or None, the table's note when the backbone has no text tower)."""
    cfg = scorer.config
    if enc_id is not None and cfg.text_dim == cfg.video_dim and cfg.text_encoder == "xclip":
        prompt = caption_cache([ZERO_SHOT_PROMPT], enc_id, encode, cache_dir)[0]
        return zero_shot_head(prompt, data, splits), ""
    return None, (
        "X-CLIP zero-shot: n/a — the backbone has no text tower in its video embedding "
        "space (offline default / MiniLM captions); pass --backbone with an X-CLIP "
        "checkpoint for this row."
    )


def _train_all_heads(scorer, data, splits, variants, seeds, tcfg, progress, hooks):
    """Every trained variant x seed, in that order (one tqdm bar over all epochs)."""
    trained = [v for v in variants if v in VARIANTS]
    bar = None
    if progress:
        bar = tqdm(total=len(trained) * len(seeds) * tcfg.epochs, desc="training heads",
                   unit="epoch")  # fmt: skip
    try:
        return [
            train_heads(scorer, data, splits, v, s, tcfg, bar, parallel=hooks.heads_parallel)
            for v in trained
            for s in seeds
        ]
    finally:
        if bar is not None:
            bar.close()


def _anticipation_heads(scorer, data, splits, variants, seeds, tcfg, acfg, horizon):
    """The anticipation rows asked for in ``variants`` (none: an empty list)."""
    wanted = [v for v in variants if v in ANTICIPATION_VARIANTS]
    if not wanted:
        return []
    return train_anticipation_variants(scorer, data, splits, wanted, seeds, tcfg, acfg, horizon)


def _streaming_stage(run_dir, scorer, results, man, cache_dir, streaming, plots, progress):
    """``{"streaming": summary}`` for metrics.json (``streaming.md`` and its plot written), or
    ``{}`` when ``streaming`` is None."""
    if streaming is None:
        return {}
    summary, traces = run_streaming(scorer, results, man, cache_dir, streaming, progress=progress)
    write_streaming(run_dir, summary, traces, ROW_NAMES, plots)
    return {"streaming": summary}


def _backbone_stage(scorer, man, captions, tcfg, bcfg, seed, progress, skip_bad, run_dir):
    """Train the backbone on the training split; save it under ``run_dir/backbone`` (if given)."""
    if captions is None:
        raise ValueError("backbone training needs caption embeddings (a text encoder)")
    pre_splits = split_indices(man.records, seed, tcfg.val_fraction)
    info = train_backbone(scorer, man, pre_splits["train"], man.records, captions, bcfg, seed,
                          progress, skip_bad=skip_bad)  # fmt: skip
    info["trained"] = True
    if run_dir is not None:
        scorer.save_pretrained(run_dir / "backbone")
    return info


def _run_info(t0, manifest, man, cache, splits, seeds, variants, main_variant, scorer, tcfg,
              bcfg, backbone_info, enc_id, results) -> dict[str, Any]:  # fmt: skip
    """The run's ``run.json`` (argv, inputs, configs, versions, timings, training curves)."""
    head_seconds = [r.seconds for r in results if r.variant != "zero_shot"]
    return {
        "argv": sys.argv,
        "manifest": str(Path(manifest).resolve()),
        "cache": {
            "path": str(cache.path),
            "hit": cache.hit,
            "backbone_calls": cache.backbone_calls,
        },
        "skipped_clips": cache.skipped,
        "skipped_manifest_lines": man.skipped_lines,
        "splits": {k: int(v.size) for k, v in splits.items()},
        "seeds": seeds,
        "variants": list(variants),
        "main_variant": main_variant,
        "scorer_config": scorer.config.to_dict(),
        "train_config": tcfg.to_dict(),
        "backbone_config": bcfg.to_dict(),
        "backbone": backbone_info,
        "text_encoder": enc_id,
        "versions": _versions(),
        "timings_s": {
            "total": time.perf_counter() - t0,
            "head_training_total": float(sum(head_seconds)),
            "head_training_mean_per_run": float(np.mean(head_seconds)) if head_seconds else 0.0,
        },
        "training_curves": {f"{r.variant}_seed{r.seed}": r.losses for r in results if r.losses},
        "loss_weights": {
            f"{r.variant}_seed{r.seed}": r.loss_weights for r in results if r.loss_weights
        },
    }


def _splits(
    records: list, seed: int, val_fraction: float, balance: bool, types: tuple[str, ...] | None
) -> tuple[dict[str, np.ndarray], int]:
    """The train / val / test indices: only the collisions of ``types`` (None: all), then
    balanced by driving agent if asked; and how many collision clips the types dropped."""
    splits = split_indices(records, seed, val_fraction)
    dropped = 0
    if types is not None:
        kept = {k: keep_collision_types(records, v, types) for k, v in splits.items()}
        dropped = sum(splits[k].size - kept[k].size for k in splits)
        splits = kept
    if balance:
        splits = {k: balance_by_agent(records, v, seed) for k, v in splits.items()}
    return splits, dropped


def train_scorer(
    manifest: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    mil: bool = True,
    backbone: str | os.PathLike | None = None,
    train_backbone_too: bool = False,
    epochs: int = 50,
    seed: int = 0,
    n_seeds: int = 5,
    variants: tuple[str, ...] = PAPER_VARIANTS,
    scorer_config=None,
    train_config: TrainConfig | None = None,
    backbone_config: BackboneTrainConfig | None = None,
    cache_dir: str | os.PathLike | None = None,
    skip_bad: bool = False,
    plots: bool = True,
    progress: bool = True,
    export_counterpart: bool = True,
    parallel: ParallelHooks | None = None,
    main: str | None = None,
    anticipation: AnticipationConfig | None = None,
    streaming: StreamingConfig | None = None,
    balance_agents: bool = False,
    collision_types: tuple[str, ...] | None = None,
) -> Path:
    """Train VLAAD / VLAAD-MIL (+ ablations over ``n_seeds`` seeds) and write a run directory.

    Args:
        manifest: the clip manifest (JSONL).
        out_dir: the run directory; `VLAADScorer.from_pretrained(out_dir)` loads the main scorer
            (``full`` with ``mil=True``, ``no_mil`` otherwise; first seed).
        mil: which variant becomes the main scorer.
        backbone: a local X-CLIP checkpoint or VLAAD scorer directory, used frozen; None trains
            the offline default backbone (``scorer_config`` or `ScorerConfig.embedded()`) first.
        train_backbone_too: also train a given ``backbone`` (it is frozen otherwise).
        epochs: head-training epochs (overrides ``train_config.epochs``).
        seed: first seed (backbone training, split and the first head seed).
        n_seeds: head seeds ``seed, seed + 1, ...``.
        variants: which of ``zero_shot, no_text, no_adapter, no_mil, full`` (the paper's rows,
            the default) and ``anticipation, anticipation_mil`` to train.
        scorer_config: architecture for the default backbone (tests pass `ScorerConfig.tiny(...)`).
        train_config: head hyperparameters (paper defaults).
        backbone_config: backbone-training budget.
        cache_dir: embedding cache folder (default: ``.vlaad-cache`` beside the manifest).
        skip_bad: skip unreadable clips instead of failing.
        plots: write PNG plots.
        progress: show tqdm bars.
        export_counterpart: also write the other main model as a scorer directory:
            ``out_dir/no_mil`` (clip-level VLAAD) when ``mil``, else ``out_dir/full``.
        parallel: data-parallel hooks (None: this one process does everything); only the main
            process writes the run directory.
        main: the variant saved as the run's scorer (default ``full`` / ``no_mil`` by ``mil``).
        anticipation: the anticipation rows' labels (default `AnticipationConfig()`).
        streaming: also run every head causally over whole validation / test episodes
            (`streaming_eval`): ``metrics.json["streaming"]``, ``streaming.md``, a plot.
        balance_agents: subsample normal clips so the driving agent does not predict the label
            (`balance.balance_by_agent`, per split).
        collision_types: learn (and pick thresholds) only from the collision clips of these
            infraction types (`balance.keep_collision_types`, every split; normal clips all kept;
            None: all). The streaming evaluation still runs over whole episodes, every collision
            counted.

    Returns:
        The run directory.
    """
    t0 = time.perf_counter()
    hooks = parallel or ParallelHooks()
    if isinstance(n_seeds, bool) or not isinstance(n_seeds, int) or not 1 <= n_seeds <= 100:
        raise ValueError(f"n_seeds must be an int in [1, 100], got {n_seeds!r}")
    variants, main_variant = _main_variants(tuple(variants), mil, main)
    tcfg = replace(train_config or TrainConfig(), epochs=epochs)
    bcfg = backbone_config or BackboneTrainConfig()
    run_dir = Path(out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    man = load_manifest(manifest, skip_bad=skip_bad)
    cache_dir = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"

    scorer, backbone_dir, needs_training = build_scorer(backbone, scorer_config, seed)
    needs_training = needs_training or train_backbone_too
    enc_id, encode = text_encoder(scorer.config, backbone_dir)
    if encode is None and any(VARIANTS[v][1] for v in variants if v in VARIANTS):
        raise ValueError(
            f"no text encoder for text_encoder={scorer.config.text_encoder!r}: variants with text "
            "need MiniLM (text_encoder='minilm') or an X-CLIP checkpoint with its tokenizer"
        )
    captions_all = _captions(man, enc_id, encode, cache_dir, hooks)
    backbone_info: dict[str, Any] = {"trained": False}
    if needs_training:
        backbone_info = _backbone_stage(scorer, man, captions_all, tcfg, bcfg, seed, progress,
                                        skip_bad, run_dir if hooks.is_main else None)  # fmt: skip

    cache = hooks.embedding_cache(scorer, man, cache_dir, skip_bad=skip_bad, progress=progress)
    data = align_data(man, cache, captions_all)
    splits, dropped = _splits(data.records, seed, tcfg.val_fraction, balance_agents,
                              collision_types)  # fmt: skip
    seeds = list(range(seed, seed + n_seeds))

    results: list[HeadResult] = []
    note = ""
    if "zero_shot" in variants:
        zero, note = _zero_shot(scorer, enc_id, encode, cache_dir, data, splits)
        results += [zero] if zero is not None else []
    results += _train_all_heads(scorer, data, splits, variants, seeds, tcfg, progress, hooks)
    if not hooks.is_main:
        return run_dir
    acfg = anticipation or AnticipationConfig()
    horizon = resolve_horizon(acfg.horizon_s, man.records)
    results += _anticipation_heads(scorer, data, splits, variants, seeds, tcfg, acfg, horizon)

    final = save_final_scorer(
        run_dir, scorer, results, main_variant, seed, manifest, cache, tcfg,
        backbone=str(backbone_dir.resolve()) if backbone_dir else None,
        backbone_trained=bool(backbone_info.get("trained")), **hooks.provenance,
    )  # fmt: skip
    counterpart = "no_mil" if mil else "full"
    if export_counterpart and counterpart in variants:
        export_variant(run_dir, counterpart, run_dir / counterpart, seed)

    eval_split = "test" if splits["test"].size else "val"
    run_info = _run_info(t0, manifest, man, cache, splits, seeds, variants, main_variant, scorer,
                         tcfg, bcfg, backbone_info, enc_id, results)  # fmt: skip
    if cache.skipped:
        warnings.warn(f"skipped {len(cache.skipped)} unreadable clip(s)", stacklevel=2)
    extra = {
        "skipped": len(cache.skipped) + len(man.skipped_lines),
        "anticipation": {**acfg.to_dict(), "horizon_s": horizon},
        "agent_confound": {k: agent_confound(data.records, v) for k, v in splits.items() if v.size},
        **_streaming_stage(run_dir, scorer, results, man, cache_dir, streaming, plots, progress),
    }
    run_info["balance_agents"] = balance_agents
    run_info["collision_types"] = None if collision_types is None else list(collision_types)
    run_info["collision_clips_dropped"] = dropped
    write_outputs(run_dir, final, results, data, splits[eval_split], eval_split,
                  tcfg.eval_batch_size, main_variant, note, extra, plots)  # fmt: skip
    run_info["timings_s"]["total"] = time.perf_counter() - t0
    write_json(run_dir / "run.json", run_info)
    return run_dir


def export_variant(
    run_dir: str | os.PathLike,
    variant: str,
    out_dir: str | os.PathLike | None = None,
    seed: int | None = None,
) -> Path:
    """Write one trained head of a run as a standalone scorer directory.

    E.g. ``export_variant(run, "no_mil")`` gives the clip-level VLAAD scorer of a run whose main
    scorer is VLAAD-MIL (same frozen backbone), loadable with `VLAADScorer.from_pretrained` and
    `RiskToken.from_pretrained`.

    Args:
        run_dir: written by :func:`train_scorer`.
        variant: ``full``, ``no_mil``, ``no_text``, ``no_adapter``, ``anticipation`` or
            ``anticipation_mil``.
        out_dir: destination (default ``run_dir / variant``).
        seed: which seed's head (default: the run's first seed).

    Returns:
        The scorer directory.
    """
    trainable = (*VARIANTS, *ANTICIPATION_VARIANTS)
    if variant not in trainable:
        raise ValueError(f"variant must be one of {list(trainable)}, got {variant!r}")
    run_dir = Path(run_dir)
    root = VLAADScorer.from_pretrained(run_dir)
    heads = [r for r in load_heads(run_dir) if r.variant == variant]
    if not heads:
        raise ValueError(f"{run_dir}: no {variant!r} heads (trained variants: see heads/)")
    seed = min(r.seed for r in heads) if seed is None else seed
    match = [r for r in heads if r.seed == seed]
    if not match:
        raise ValueError(
            f"{run_dir}: no {variant!r} head for seed {seed}; seeds: {sorted(r.seed for r in heads)}"
        )
    res = match[0]
    scorer = make_head(root, res.use_adapter, seed)
    scorer.load_state_dict({**scorer.state_dict(), **res.state})
    scorer.threshold = res.threshold
    scorer.provenance = {**root.provenance, "variant": variant, "mil": res.mil, "seed": seed}
    scorer.frame_stats = root.frame_stats
    out = Path(out_dir) if out_dir is not None else run_dir / variant
    scorer.save_pretrained(out)
    return out


def evaluate_run(
    run_dir: str | os.PathLike,
    manifest: str | os.PathLike,
    *,
    split: str = "held-out",
    cache_dir: str | os.PathLike | None = None,
    skip_bad: bool = False,
    plots: bool = True,
    progress: bool = True,
    streaming: StreamingConfig | None = None,
) -> dict[str, Any]:
    """Evaluate every head of a run directory on a manifest; rewrite its metrics, table, plots.

    Args:
        run_dir: written by :func:`train_scorer`.
        manifest: clips to evaluate (the training manifest, or another domain's).
        split: ``held-out`` (``test`` clips, or ``val`` when there are none), ``train``, ``val``,
            ``test`` or ``all``.
        cache_dir: embedding cache folder (default: beside the manifest).
        skip_bad: skip unreadable clips.
        plots: write PNG plots.
        progress: tqdm bars.
        streaming: also run every head causally over the manifest's whole episodes
            (thresholds on its ``threshold_split``, metrics on its ``report_split``).

    Returns:
        The metrics dict written to ``run_dir/metrics.json``.
    """
    valid = ("held-out", "train", "val", "test", "all")
    if split not in valid:
        raise ValueError(f"split must be one of {valid}, got {split!r}")
    run_dir = Path(run_dir)
    scorer = VLAADScorer.from_pretrained(run_dir)
    results = load_heads(run_dir)
    man = load_manifest(manifest, skip_bad=skip_bad)
    cache_dir = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"
    cache = embedding_cache(scorer, man, cache_dir, skip_bad=skip_bad, progress=progress)
    data = align_data(man, cache, None)
    names = np.array([r.split for r in data.records])
    if split == "held-out":
        chosen = "test" if (names == "test").any() else "val"
        idx = np.nonzero(names == chosen)[0]
    elif split == "all":
        chosen, idx = "all", np.arange(len(data.records))
    else:
        chosen, idx = split, np.nonzero(names == split)[0]
    if idx.size == 0:
        raise ValueError(
            f"{man.path}: no clips in split {chosen!r} (splits present: "
            f"{sorted(set(names.tolist()))}); pass --split all to evaluate every clip"
        )
    main_variant = scorer.provenance.get("variant", "full")
    note = ""
    if not any(r.variant == "zero_shot" for r in results):
        note = "X-CLIP zero-shot: n/a (not trained in this run; needs an X-CLIP text tower)."
    extra = _streaming_stage(run_dir, scorer, results, man, cache_dir, streaming, plots, progress)
    return write_outputs(
        run_dir,
        scorer,
        results,
        data,
        idx,
        chosen,
        64,
        main_variant,
        note,
        {
            "manifest": str(Path(manifest).resolve()),
            "skipped": len(cache.skipped) + len(man.skipped_lines),
            "cache_hit": cache.hit,
            **extra,
        },
        plots,
    )
