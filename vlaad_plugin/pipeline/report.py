"""The pipeline's report stage: ``results.json`` / ``results.md``, plots, risk traces and a GIF."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write_json, atomic_write_text
from vlaad_plugin.closedloop import figures, report, stats
from vlaad_plugin.closedloop.report import ROWS
from vlaad_plugin.closedloop.rollout import run_episode
from vlaad_plugin.pipeline.presets import PipelinePreset
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pipeline.stages import Evaluation
from vlaad_plugin.recipes.base import stored_rates
from vlaad_plugin.scorer import VLAADScorer
from vlaad_plugin.token import RiskToken

__all__ = ["finalise_timings", "git_head", "versions", "write_report"]

_VERSIONED = (
    "vlaad-plugin",
    "torch",
    "transformers",
    "numpy",
    "gymnasium",
    "highway-env",
    "scipy",
    "stable-baselines3",
    "lerobot",
)


def versions() -> dict[str, str]:
    """Python, platform, CPU count and the versions of the packages a result depends on."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in _VERSIONED:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    out["cpus"] = str(os.cpu_count())
    return out


def git_head() -> str | None:
    """The commit of the checkout this package runs from (None outside a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def _collision_episode(rows: Mapping[str, list[dict]]) -> tuple[str, dict] | None:
    for row in ROWS:
        for rec in rows.get(row, []):
            if any(i["type"] != "stuck" for i in rec["infractions"]):
                return row, rec
    return None


def _per_tick(rows: Mapping[str, list[dict]]) -> dict[str, dict[str, float]]:
    """Per-tick milliseconds of each row (tick-weighted over its episodes)."""
    per_tick = {}
    for row, records in rows.items():
        keys = ("policy", "token", "sim", "render")
        ticks = np.array([rec["ticks"] for rec in records], dtype=np.float64)
        per_tick[row] = {
            k: float(np.average([rec["timing_ms"][k] for rec in records], weights=ticks))
            for k in keys
        }
    return per_tick


def _risk_traces(
    root: Path, rows: Mapping[str, list[dict]], ev: Evaluation, scorer_dirs: Mapping[str, Path]
) -> dict[str, Any]:
    """Risk traces of both tokens on one evaluation episode (the first with a collision), plotted
    and animated under ``root / "plots"``."""
    picked = _collision_episode(rows)
    plots = root / "plots"
    trace_info: dict[str, Any] = {}
    if picked is None:
        row, rec = "baseline", rows["baseline"][0]
        trace_info["note"] = "no evaluation episode had a collision; traces of the first episode"
    else:
        row, rec = picked
    route = next(rt for rt in ev.routes if rt.name == rec["route"])
    agent = ev.factories[row].build()
    cfg = ev.rollout
    replay = run_episode(agent, route, rec["seed"], cfg.replace(record_frames=True))
    frames = replay.pop("frames")
    traces = {}
    for name, label in (("vlaad_mil", "VLAAD-MIL"), ("vlaad", "VLAAD (no MIL)")):
        # The replay's frames are recorded at the frame rate: one token step per frame.
        token = RiskToken(
            VLAADScorer.from_pretrained(scorer_dirs[name]),
            frame_stride=stored_rates().frame_stride,
        )
        traces[label] = [float(token.step(f)) for f in frames]
    frame_hz = cfg.control_hz / cfg.frame_stride
    collision = [i for i in replay["infractions"] if i["type"] != "stuck"]
    collision_s = collision[0]["tick"] / cfg.control_hz if collision else None
    title = f"{row} on {rec['route']} (seed {rec['seed']}): {replay['outcome']}" + (
        f", {collision[0]['type']} collision" if collision else ""
    )
    report.plot_risk_traces(
        traces, frame_hz, plots / "risk_traces.png", collision_s=collision_s, title=title
    )
    collision_frame = None if collision_s is None else int(collision_s * frame_hz)
    report.write_risk_gif(
        frames, traces, frame_hz, plots / "episode_risk.gif", collision_frame=collision_frame
    )
    trace_info.update(
        {
            "row": row,
            "route": rec["route"],
            "seed": rec["seed"],
            "replay_matches_evaluation": bool(
                abs(replay["km"] - rec["km"]) < 1e-6 and replay["outcome"] == rec["outcome"]
            ),
            "collision_s": collision_s,
            "traces": traces,
        }
    )
    return trace_info


def write_report(
    run: RunDir,
    preset: PipelinePreset,
    rows: Mapping[str, list[dict]],
    ev: Evaluation,
    scorer_dirs: Mapping[str, Path],
    *,
    policy: str,
    notes: list[str],
    extra: Mapping[str, Any],
    t_start: float,
) -> dict[str, Any]:
    """``results.json``, ``results.md``, the DS-per-route plot and the risk traces of a run."""
    root = run.root
    tests = stats.compare_rows(rows)
    trace_info = _risk_traces(root, rows, ev, scorer_dirs)
    command = None
    if sys.argv[1:2] == ["demo"]:
        command = " ".join(["vlaad", "demo", *sys.argv[2:]])
    results = report.build_results(
        rows,
        tests,
        routes=[rt.to_dict() for rt in ev.routes],
        seeds=list(ev.seeds),
        config={
            "preset": preset.to_dict(),
            "rollout": ev.rollout.to_dict(),
            "command": command,
            "notes": notes,
            "risk_trace_episode": {k: v for k, v in trace_info.items() if k != "traces"},
            **extra,
        },
        versions=versions(),
        policy=policy,
        preset=preset.name,
        timings={
            "per_tick_ms": _per_tick(rows),
            "stages_s": run.seconds(),
            "total_s": time.perf_counter() - t_start,
        },
    )
    report.write_results_json(results, root / "results.json")
    atomic_write_text(root / "results.md", report.results_markdown(results))
    report.plot_ds_per_route(results, root / "plots" / "ds_per_route.png")
    figures.plot_rows_ci(results, root / "plots" / "rows_ci.png")
    figures.plot_shield_episode(
        results, root / "plots" / "shield_episode.png", control_hz=ev.rollout.control_hz
    )
    atomic_write_json(root / "eval" / "risk_traces.json", trace_info, indent=1)
    return {"wilcoxon": tests}


def finalise_timings(run: RunDir) -> None:
    """Stage timings include the report itself: rewrite the timing part of results.md / json."""
    path = run.root / "results.json"
    results = json.loads(path.read_text())
    results["timings"]["stages_s"] = run.seconds()
    results["timings"]["total_s"] = float(sum(run.seconds().values()))
    report.write_results_json(results, path)
    atomic_write_text(run.root / "results.md", report.results_markdown(results))
