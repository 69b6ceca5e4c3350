"""What a training run writes: per-variant evaluation, ``metrics.json``, ``table.md``, plots."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write_text
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training import plots as P
from vlaad_plugin.training.heads import (
    ALL_VARIANTS,
    ANTICIPATION_VARIANTS,
    ROW_NAMES,
    HeadData,
    HeadResult,
    head_logits,
    make_head,
    zero_shot_logits,
)

__all__ = ["evaluate_heads", "results_table", "write_json", "write_outputs"]


def evaluate_heads(
    scorer, results: list[HeadResult], data: HeadData, idx: np.ndarray, batch: int
) -> dict[str, Any]:
    """Per variant: per-seed AUC/F1/accuracy at the stored threshold, localisation, ROC/traces."""
    y = data.labels[idx].numpy().astype(int)
    k = scorer.config.num_frames
    stride = scorer.config.snippet_stride
    out: dict[str, Any] = {}
    for res in results:
        if res.variant == "zero_shot":
            scores, traces = zero_shot_logits(res.prompt_embed, data, idx)
            probs, trace_probs = scores, traces  # cosine in [-1, 1]; threshold on the same scale
        else:
            head = make_head(scorer, res.use_adapter, res.seed)
            head.load_state_dict({**head.state_dict(), **res.state})
            head.eval()
            scores, traces = head_logits(head, data, idx, res.mil, batch)
            probs = M.sigmoid(scores)
            trace_probs = [M.sigmoid(t) for t in traces]
        entry = {"seed": res.seed, "threshold": res.threshold}
        if 0 < y.sum() < y.size:
            entry["auc"] = M.roc_auc(y, probs)
        else:
            entry["auc"] = float("nan")
        entry.update(M.binary_metrics(y, probs, res.threshold))
        loc = M.localisation_metrics(
            trace_probs,
            y.tolist(),
            [data.records[i].collision_frame for i in idx],
            [data.records[i].fps or DEFAULT_RATES.frame_hz for i in idx],
            res.threshold,
            k,
            stride,
        )
        entry["localisation"] = loc.to_dict()
        bucket = out.setdefault(res.variant, {"per_seed": [], "_probs": [], "_traces": []})
        bucket["per_seed"].append(entry)
        bucket["_probs"].append(probs)
        bucket["_traces"].append(trace_probs)
    for bucket in out.values():
        seeds = bucket["per_seed"]
        for key in ("auc", "f1", "accuracy", "balanced_accuracy", "threshold"):
            mean, std = M.mean_std([s[key] for s in seeds])
            bucket[key] = {"mean": mean, "std": std}
        for key in seeds[0]["localisation"]:
            mean, std = M.mean_std([s["localisation"][key] for s in seeds])
            bucket.setdefault("localisation", {})[key] = {"mean": mean, "std": std}
    return out


def _fmt(stat: dict[str, float] | None) -> str:
    if stat is None or stat["mean"] is None or math.isnan(stat["mean"]):
        return "n/a"
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}"


def results_table(
    variants: dict[str, Any],
    n_eval: int,
    split: str,
    n_seeds: int,
    note: str,
    events: int | None = None,
) -> str:
    """The run's ``table.md``: the paper's rows (AUC/F1/accuracy) and the localisation table.

    Anticipation rows appear only when trained; ``events`` (collision events, not clips: the
    re-cuts of one collision are one event) is printed beside the clip count.
    """
    counted = f"{n_eval} clips" + (f", {events} collision events" if events is not None else "")
    lines = [
        f"Evaluation on split `{split}` ({counted}), mean ± std over {n_seeds} seed(s); "
        "F1 and accuracy at the validation-chosen threshold (Youden's J).",
        "",
        "| Model | AUC (↑) | F1 (↑) | Acc. (↑) |",
        "|---|---|---|---|",
    ]
    for name in ALL_VARIANTS:
        v = variants.get(name)
        row = ROW_NAMES[name]
        if v is None and name in ANTICIPATION_VARIANTS:
            continue
        if v is None:
            lines.append(f"| {row} | n/a | n/a | n/a |")
        else:
            lines.append(f"| {row} | {_fmt(v['auc'])} | {_fmt(v['f1'])} | {_fmt(v['accuracy'])} |")
    lines += [
        "",
        "Temporal localisation (clips with a collision frame; snippet time = its last frame):",
        "",
        "| Model | peak within ±1 s (↑) | warned before impact (↑) | lead time s | "
        "false-alarm rate on normal snippets (↓) |",
        "|---|---|---|---|---|",
    ]
    for name in ("no_mil", "full", *ANTICIPATION_VARIANTS):
        v = variants.get(name)
        if v is None:
            continue
        loc = v["localisation"]
        lines.append(
            f"| {ROW_NAMES[name]} | {_fmt(loc['peak_within_tol'])} | {_fmt(loc['warned_share'])} "
            f"| {_fmt(loc['lead_time_mean_s'])} | {_fmt(loc['false_alarm_rate'])} |"
        )
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(obj):
    """NaN -> None, drop private keys, for strict JSON."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_outputs(
    run_dir: Path,
    scorer,
    results: list[HeadResult],
    data: HeadData,
    idx: np.ndarray,
    split: str,
    batch: int,
    main_variant: str,
    note: str,
    extra: dict[str, Any],
    plots: bool,
) -> dict[str, Any]:
    """Evaluate ``results`` on clips ``idx``; write ``metrics.json``, ``table.md`` (and plots).

    Returns:
        The metrics dict written to ``run_dir/metrics.json`` (``extra`` merged in).
    """
    variants = evaluate_heads(scorer, results, data, idx, batch)
    main = variants[main_variant]
    hits = [data.records[i] for i in idx if data.records[i].label == "collision"]
    events = len({r.parent_id or r.clip_id for r in hits})
    metrics = {
        "auc": main["auc"]["mean"],
        "f1": main["f1"]["mean"],
        "accuracy": main["accuracy"]["mean"],
        "threshold": float(scorer.threshold),
        "variant": main_variant,
        "split": split,
        "n_clips": int(idx.size),
        "n_collision": int(data.labels[idx].sum()),
        "n_collision_events": events,
        "seeds": sorted({r.seed for r in results if r.variant != "zero_shot"}),
        "variants": variants,
        **extra,
    }
    n_seeds = len(metrics["seeds"])
    write_json(run_dir / "metrics.json", metrics)
    atomic_write_text(
        run_dir / "table.md",
        results_table(variants, int(idx.size), split, n_seeds, note, events),
    )
    if plots:
        P.write_all(
            run_dir / "plots",
            variants,
            data,
            idx,
            scorer.config.num_frames,
            scorer.config.snippet_stride,
        )
    return metrics


def write_json(path: Path, obj: Any) -> Path:
    """``obj`` as strict JSON (NaN -> null, ``_private`` keys dropped), written atomically."""
    return atomic_write_text(path, json.dumps(_clean(obj), indent=2, default=_json_default))
