"""Streaming evaluation of a run's heads over whole held-out episodes, as the token runs.

Every head of a run shares one frozen backbone, so the causal-window embeddings of each episode
frame are computed once (`vlaad_plugin.training.episodes.embed_episodes`) and each head only adds
its adapter + detector. Per head: the threshold is chosen on the validation episodes only
(`StreamingConfig.rule`), the metrics are reported on the test episodes (held-out scenario
variants, seeds disjoint from validation). A manifest without a test split reports on the
validation episodes and says so in ``note``.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaad_plugin._io import atomic_write, atomic_write_text
from vlaad_plugin.strict import StrictConfig, check_choice, check_float, check_optional_float
from vlaad_plugin.training import metrics as M
from vlaad_plugin.training.anticipation import default_horizon_s
from vlaad_plugin.training.cache import LoadedManifest
from vlaad_plugin.training.episodes import (
    Episode,
    EpisodeEmbeddings,
    embed_episodes,
    episode_oracle,
    episode_trace,
    episode_traces,
    stitch_episodes,
)
from vlaad_plugin.training.heads import HeadResult, make_head
from vlaad_plugin.training.streaming import (
    THRESHOLD_RULES,
    RiskTrace,
    select_threshold,
    streaming_report,
)

__all__ = [
    "ORACLE_ROW",
    "STREAM_KEYS",
    "oracle_streaming",
    "oracle_traces",
    "StreamingConfig",
    "resolve_horizon",
    "episode_captions",
    "head_from_result",
    "streaming_evaluation",
    "streaming_table",
    "plot_streaming_traces",
    "redraw_traces",
    "run_streaming",
    "write_streaming",
]

STREAM_KEYS = (
    "window_auc",
    "window_ap",
    "episode_auc",
    "episode_ap",
    "mtta_s",
    "mtta_warned_s",
    "warned_share",
    "tta_at_recall_s",
    "peak_within_tol",
    "false_alarms_per_min",
    "threshold",
)
"""The scalar metrics aggregated over seeds (mean ± std)."""


@dataclass(frozen=True)
class StreamingConfig(StrictConfig):
    """How the streaming evaluation picks thresholds and what it calls a warning.

    Attributes:
        horizon_s: H of the window labels; None: from the data (`default_horizon_s`).
        rule: threshold rule on validation episodes (`streaming.THRESHOLD_RULES`).
        recall: the episode recall of "TTA at recall" (and of ``rule="recall"``).
        tolerance_s: the peak counts as localised within this many seconds of the collision.
        threshold_split: episodes the thresholds are chosen on.
        report_split: episodes the metrics are reported on (falls back to ``threshold_split``
            when the manifest has none).
    """

    horizon_s: float | None = None
    rule: str = "youden"
    recall: float = 0.8
    tolerance_s: float = 1.0
    threshold_split: str = "val"
    report_split: str = "test"

    def __post_init__(self) -> None:
        check_optional_float(self, "horizon_s", minimum=0.0, inclusive=False)
        check_choice(self, "rule", THRESHOLD_RULES)
        check_float(self, "recall", minimum=0.0, maximum=1.0, inclusive=False)
        check_float(self, "tolerance_s", minimum=0.0)
        check_choice(self, "threshold_split", ("train", "val", "test"))
        check_choice(self, "report_split", ("train", "val", "test"))


def resolve_horizon(horizon_s: float | None, records: Sequence) -> float:
    """``horizon_s``, or H from the collision clips of ``records`` (`default_horizon_s`)."""
    if horizon_s is not None:
        return float(horizon_s)
    hits = [r for r in records if r.label == "collision" and r.collision_frame is not None]
    fps = float(hits[0].fps or 4.0) if hits else 4.0
    return default_horizon_s([r.collision_frame for r in hits], fps)


def episode_captions(episodes: Sequence, records: Sequence, captions: torch.Tensor | None):
    """One caption row per episode: its collision clip's caption, else its first clip's.

    Args:
        records: the manifest records, aligned with the rows of ``captions`` ``(N, D)``.

    Returns:
        ``(captions (E, D) or None, caption_ids (E,))``.
    """
    row = {r.clip_id: i for i, r in enumerate(records)}
    picked, names = [], []
    for ep in episodes:
        recs = [r for r, _ in ep.parts]
        rec = next((r for r in recs if r.label == "collision"), recs[0])
        picked.append(row[rec.clip_id])
        names.append(rec.caption)
    ids: dict[str, int] = {}
    caption_ids = torch.tensor([ids.setdefault(n, len(ids)) for n in names], dtype=torch.int64)
    if captions is None:
        return None, caption_ids
    return captions[torch.tensor(picked, dtype=torch.int64)], caption_ids


def head_from_result(scorer, res: HeadResult):
    """The scorer with one trained head's weights (sharing the frozen video encoder)."""
    head = make_head(scorer, res.use_adapter, res.seed)
    head.load_state_dict({**head.state_dict(), **res.state})
    return head.eval()


ORACLE_ROW = "oracle"
"""Variant key of the streaming reference row read off the recorded oracle risk (a collection
made with ``record_oracle``): what a scorer that matched the privileged oracle would score."""


def oracle_traces(episodes: Sequence[Episode], select: Sequence[int]) -> list[RiskTrace] | None:
    """`RiskTrace` of the recorded oracle risk per selected episode, or None when any lacks it."""
    traces = []
    for i in select:
        ep = episodes[i]
        risk = episode_oracle(ep)
        if risk is None:
            return None
        traces.append(episode_trace(ep, risk))
    return traces


def _aggregate(per_seed: list[dict]) -> dict[str, dict[str, float]]:
    out = {}
    for key in STREAM_KEYS:
        mean, std = M.mean_std([s["overall"][key] for s in per_seed])
        out[key] = {"mean": mean, "std": std}
    return out


def streaming_evaluation(
    scorer,
    results: Sequence[HeadResult],
    emb: EpisodeEmbeddings,
    config: StreamingConfig,
    horizon_s: float,
) -> tuple[dict[str, Any], dict[str, list[RiskTrace]]]:
    """Streaming metrics of every trained head (zero-shot rows are left out), plus the
    `ORACLE_ROW` reference when every episode has a recorded oracle risk.

    Returns:
        ``(summary, traces)``: the JSON-ready summary (per variant: per seed overall / per
        scenario / per source, and mean ± std over seeds) and, per variant, the first seed's
        report-split traces (for plots).
    """
    rows = []
    for res in results:
        if res.variant == "zero_shot":
            continue
        head = head_from_result(scorer, res)
        rows.append((res.variant, res.seed, lambda sel, head=head: episode_traces(head, emb, sel)))
    return _evaluate(emb.episodes, rows, config, horizon_s)


def oracle_streaming(
    records: Sequence, config: StreamingConfig | None = None
) -> tuple[dict[str, Any], dict[str, list[RiskTrace]]]:
    """`streaming_evaluation`'s `ORACLE_ROW` alone, from a manifest's records: no scorer and no
    embedding, so comparing recorded oracles (``vlaad collect --record-oracle SPEC``) costs
    seconds. A ValueError when the threshold or report episodes lack a recorded oracle risk."""
    config = config or StreamingConfig()
    wanted = {config.threshold_split, config.report_split}
    episodes = [e for e in stitch_episodes(records) if e.split in wanted]
    summary, traces = _evaluate(episodes, [], config, resolve_horizon(config.horizon_s, records))
    if ORACLE_ROW not in summary["variants"]:
        raise ValueError(
            "oracle_streaming: an episode has no recorded oracle risk; collect with "
            "--record-oracle [SPEC]"
        )
    return summary, traces


def _evaluate(
    episodes: Sequence[Episode],
    rows: Sequence[tuple[str, int, Callable[[Sequence[int]], list[RiskTrace]]]],
    config: StreamingConfig,
    horizon_s: float,
) -> tuple[dict[str, Any], dict[str, list[RiskTrace]]]:
    """The summary of `streaming_evaluation`: each ``(variant, seed, traces_of)`` row, whose
    ``traces_of(select)`` gives the traces of those episodes, then the oracle reference."""
    val = [i for i, e in enumerate(episodes) if e.split == config.threshold_split]
    test = [i for i, e in enumerate(episodes) if e.split == config.report_split]
    note = ""
    if not test:
        test = val
        note = (
            f"no {config.report_split!r} episodes: thresholds and metrics both on "
            f"{config.threshold_split!r} (optimistic)"
        )
    elif config.report_split == config.threshold_split:
        note = (
            f"thresholds and metrics both on {config.threshold_split!r}: the threshold-dependent "
            "figures are optimistic (window / episode AUC and AP do not use the threshold)"
        )
    summary: dict[str, Any] = {
        "config": config.to_dict(),
        "horizon_s": horizon_s,
        "threshold_episodes": len(val),
        "report_split": config.report_split if not note else config.threshold_split,
        "report_episodes": len(test),
        "report_collision_events": sum(
            episodes[i].collision_frame is not None
            and 0 < episodes[i].collision_frame <= episodes[i].length
            for i in test
        ),
        "note": note,
        "variants": {},
    }
    traces_out: dict[str, list[RiskTrace]] = {}

    def add(variant: str, seed: int, val_traces, test_traces) -> None:
        threshold = select_threshold(val_traces, horizon_s, config.rule, config.recall)
        report = streaming_report(
            test_traces,
            threshold,
            horizon_s,
            tolerance_s=config.tolerance_s,
            recall=config.recall,
        )
        bucket = summary["variants"].setdefault(variant, {"per_seed": []})
        bucket["per_seed"].append({"seed": seed, "threshold": threshold, **report})
        traces_out.setdefault(variant, test_traces)

    for variant, seed, traces_of in rows:
        add(variant, seed, traces_of(val), traces_of(test))
    oracle_val, oracle_test = oracle_traces(episodes, val), oracle_traces(episodes, test)
    if oracle_val is not None and oracle_test is not None:  # the privileged reference row
        add(ORACLE_ROW, 0, oracle_val, oracle_test)
    for bucket in summary["variants"].values():
        bucket["mean_std"] = _aggregate(bucket["per_seed"])
    return summary, traces_out


def _fmt(stat: dict[str, float], digits: int = 3) -> str:
    mean = stat.get("mean")
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    return f"{mean:.{digits}f} ± {stat['std']:.{digits}f}"


def streaming_table(summary: dict[str, Any], row_names: dict[str, str] | None = None) -> str:
    """Markdown: one row per variant, collision events beside every AUC / AP."""
    row_names = row_names or {}
    events = summary["report_collision_events"]
    lines = [
        f"Streaming evaluation (causal, every frame) on `{summary['report_split']}`: "
        f"{summary['report_episodes']} episodes, {events} collision events; thresholds chosen "
        f"on `{summary['config']['threshold_split']}` ({summary['config']['rule']}); "
        f"horizon H = {summary['horizon_s']:g} s; mean ± std over seeds.",
        "",
        "| Model | events | window AUC | window AP | episode AUC (max before impact) | "
        "mTTA s | TTA@R80 s | peak ±1 s | false alarms / min |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for variant, bucket in summary["variants"].items():
        m = bucket["mean_std"]
        lines.append(
            f"| {row_names.get(variant, variant)} | {events} | {_fmt(m['window_auc'])} | "
            f"{_fmt(m['window_ap'])} | {_fmt(m['episode_auc'])} | {_fmt(m['mtta_s'], 2)} | "
            f"{_fmt(m['tta_at_recall_s'], 2)} | {_fmt(m['peak_within_tol'], 2)} | "
            f"{_fmt(m['false_alarms_per_min'], 2)} |"
        )
    lines += _breakdown(summary, row_names, "per_scenario", "scenario")
    lines += _breakdown(summary, row_names, "per_source", "driving agent")
    lines += _breakdown(summary, row_names, "per_camera", "camera")
    if summary["note"]:
        lines += ["", f"Note: {summary['note']}."]
    return "\n".join(lines) + "\n"


def _one(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _breakdown(summary: dict, row_names: dict, key: str, what: str) -> list[str]:
    """Rows per scenario (driving agent, camera) of the first seed of every variant; none when
    the report has no such groups (``per_camera``: only a multi-camera collection has it)."""
    if not any(key in bucket["per_seed"][0] for bucket in summary["variants"].values()):
        return []
    lines = [
        "",
        f"Per {what} (first seed; n/a: one class only in that group):",
        "",
        f"| Model | {what} | events | collision-free episodes | window AUC | window AP | "
        "episode AUC | mTTA s | false alarms / min |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for variant, bucket in summary["variants"].items():
        for group, m in bucket["per_seed"][0].get(key, {}).items():
            lines.append(
                f"| {row_names.get(variant, variant)} | {group} | {m['n_collision_events']} | "
                f"{m['n_collision_free']} | {_one(m['window_auc'])} | {_one(m['window_ap'])} | "
                f"{_one(m['episode_auc'])} | {_one(m['mtta_s'], 2)} | "
                f"{_one(m['false_alarms_per_min'], 2)} |"
            )
    return lines


def plot_streaming_traces(
    path: str | os.PathLike,
    traces: dict[str, list[RiskTrace]],
    thresholds: dict[str, float],
    n: int = 4,
) -> Path | None:
    """Risk traces of the first ``n`` collision episodes, per model, warning time marked.

    Each panel: one episode; a line per model; the collision (red), each model's threshold
    (dashed) and first pre-impact crossing (dot, with its TTA).
    """
    import matplotlib  # optional extra (plots), imported when a plot is drawn

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    first = next(iter(traces.values()), [])
    picks = [i for i, t in enumerate(first) if t.impact_seen][:n]
    if not picks:
        return None
    fig, axes = plt.subplots(len(picks), 1, figsize=(6.4, 2.2 * len(picks)), squeeze=False)
    for ax, i in zip(axes[:, 0], picks, strict=True):
        for k, (name, model_traces) in enumerate(traces.items()):
            tr = model_traces[i]
            t = np.arange(tr.risk.size) / tr.hz
            ax.plot(t, tr.risk, color=f"C{k}", label=name, lw=1.2)
            thr = thresholds.get(name, float("nan"))
            ax.axhline(thr, color=f"C{k}", ls="--", lw=0.8)
            hit = np.flatnonzero(tr.scored >= thr)
            if hit.size:
                lead = (tr.collision_tick - hit[0]) / tr.hz
                ax.plot(hit[0] / tr.hz, tr.risk[hit[0]], "o", color=f"C{k}", ms=5)
                ax.annotate(f"{lead:.2f} s", (hit[0] / tr.hz, tr.risk[hit[0]]), fontsize=7)
        ax.axvline(first[i].collision_tick / first[i].hz, color="red", lw=1.0)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("risk")
        ax.set_title(f"{first[i].episode_id} ({first[i].scenario})", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("time in the stretch [s] (red: collision)")
    fig.tight_layout()
    out = Path(path)
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))
    plt.close(fig)
    return out


def run_streaming(
    scorer,
    results: Sequence[HeadResult],
    manifest: LoadedManifest,
    cache_dir: str | os.PathLike | None,
    config: StreamingConfig,
    *,
    progress: bool = False,
) -> tuple[dict[str, Any], dict[str, list[RiskTrace]]]:
    """Stitch the manifest's threshold and report episodes, embed every frame causally
    (cached), and evaluate every head (`streaming_evaluation`)."""
    wanted = {config.threshold_split, config.report_split}
    episodes = [e for e in stitch_episodes(manifest.records) if e.split in wanted]
    emb = embed_episodes(scorer, manifest, episodes, cache_dir, progress=progress)
    horizon = resolve_horizon(config.horizon_s, manifest.records)
    return streaming_evaluation(scorer, results, emb, config, horizon)


def write_streaming(
    run_dir: str | os.PathLike,
    summary: dict[str, Any],
    traces: dict[str, list[RiskTrace]],
    row_names: dict[str, str] | None = None,
    plots: bool = True,
) -> Path:
    """``streaming.md`` (the table) and, with ``plots``, ``plots/streaming_traces.png``."""
    run_dir = Path(run_dir)
    path = atomic_write_text(run_dir / "streaming.md", streaming_table(summary, row_names))
    if plots and traces:
        thresholds = {v: b["per_seed"][0]["threshold"] for v, b in summary["variants"].items()}
        names = {v: (row_names or {}).get(v, v).strip("*") for v in traces}
        plot_streaming_traces(
            run_dir / "plots" / "streaming_traces.png",
            {names[v]: t for v, t in traces.items()},
            {names[v]: thr for v, thr in thresholds.items()},
        )
    return path


def redraw_traces(
    run_dir: str | os.PathLike,
    manifest: str | os.PathLike,
    variants: Sequence[str],
    out: str | os.PathLike,
    *,
    seed: int = 0,
    n: int = 4,
    cache_dir: str | os.PathLike | None = None,
    config: StreamingConfig | None = None,
) -> Path | None:
    """`plot_streaming_traces` of chosen heads of a finished `vlaad train` run (seed ``seed``),
    plus the oracle reference when the manifest records it: a figure with a few lines instead
    of every variant. The episodes' window embeddings come from the run's cache when present."""
    from vlaad_plugin.scorer import VLAADScorer  # the scorer class loads transformers
    from vlaad_plugin.training.cache import load_manifest
    from vlaad_plugin.training.heads import ROW_NAMES, load_heads

    run_dir = Path(run_dir)
    heads = {r.variant: r for r in load_heads(run_dir) if r.seed == seed}
    missing = [v for v in variants if v not in heads]
    if missing:
        raise ValueError(f"{run_dir}: no seed-{seed} heads of {missing}; it has {sorted(heads)}")
    man = load_manifest(manifest)
    cache = Path(cache_dir) if cache_dir is not None else man.root / ".vlaad-cache"
    scorer = VLAADScorer.from_pretrained(run_dir)
    results = [heads[v] for v in variants]
    summary, traces = run_streaming(scorer, results, man, cache, config or StreamingConfig())
    thresholds = {v: b["per_seed"][0]["threshold"] for v, b in summary["variants"].items()}
    names = {v: ROW_NAMES.get(v, v).strip("*") for v in traces}
    return plot_streaming_traces(
        out,
        {names[v]: t for v, t in traces.items()},
        {names[v]: thresholds[v] for v in traces},
        n=n,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m vlaad_plugin.training.streaming_eval RUN MANIFEST OUT.png --variants a,b``."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m vlaad_plugin.training.streaming_eval",
        description="Redraw a run's streaming risk traces for chosen heads (redraw_traces).",
    )
    parser.add_argument("run", type=Path, help="a finished `vlaad train` run directory")
    parser.add_argument("manifest", type=Path, help="its manifest (threshold + report episodes)")
    parser.add_argument("out", type=Path, help="the PNG to write")
    parser.add_argument("--variants", required=True, help="comma-separated heads, e.g. full")
    parser.add_argument("--seed", type=int, default=0, help="head seed (default 0)")
    parser.add_argument("--episodes", type=int, default=4, help="collision episodes drawn")
    parser.add_argument("--cache-dir", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        path = redraw_traces(args.run, args.manifest, args.variants.split(","), args.out,
                             seed=args.seed, n=args.episodes, cache_dir=args.cache_dir)  # fmt: skip
    except (ValueError, FileNotFoundError) as err:
        print(f"streaming_eval: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}" if path else "no collision episode to draw")
    return 0


if __name__ == "__main__":
    sys.exit(main())
