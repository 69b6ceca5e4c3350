"""Collect finished `vlaad train` runs into one result file (and print a markdown table).

    ./run python benchmarks/summarize_scorer_runs.py NAME=RUN [NAME=RUN ...] \
        --what "what the runs compare" --out docs/results/scorer-oracle-objective.json

Per run: the command (``run.json``'s argv), the backbone config and its training time, seeds,
versions, the test split's size, and the streaming figures of every variant (mean and std over
head seeds, the threshold chosen on validation) plus the clip-level AUC; the collection's
config (``collect_config.json`` beside the manifest) is recorded once per manifest. Printed: one
row per run and variant, window AUC / AP, episode AUC, false alarms per minute; for a run on a
multi-camera collection also one row per camera (mean / std over the head seeds).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.pipeline.report import git_head
from vlaad_plugin.training.metrics import mean_std

FIGURES = ("window_auc", "window_ap", "episode_auc", "mtta_s", "tta_at_recall_s",
           "peak_within_tol", "false_alarms_per_min", "threshold")  # fmt: skip


def _per_camera(per_seed: list[dict]) -> dict[str, dict]:
    """Per camera: its events and episodes, and each figure's mean / std over the head seeds
    (`metrics.mean_std`, as the overall figures of `vlaad train`)."""
    out = {}
    for camera, first in per_seed[0]["per_camera"].items():
        figures = {}
        for k in ("window_auc", "window_ap", "episode_auc", "false_alarms_per_min"):
            mean, std = mean_std([s["per_camera"][camera][k] for s in per_seed])
            figures[k] = {"mean": mean, "std": std}
        out[camera] = {
            "n_collision_events": first["n_collision_events"],
            "n_collision_free": first["n_collision_free"],
            **figures,
        }
    return out


def summarize(run: Path) -> dict:
    """One run's record (see the module docstring)."""
    meta = json.loads((run / "run.json").read_text())
    metrics = json.loads((run / "metrics.json").read_text())
    stream = metrics["streaming"]
    clip_auc = {v: b.get("auc") for v, b in metrics.get("variants", {}).items()}
    variants = {}
    for name, bucket in stream["variants"].items():
        variants[name] = {
            "mean_std": {k: bucket["mean_std"][k] for k in FIGURES if k in bucket["mean_std"]},
            "seeds": [s["seed"] for s in bucket["per_seed"]],
            "clip_auc": clip_auc.get(name),
        }
        if "per_camera" in bucket["per_seed"][0]:  # a multi-camera collection
            variants[name]["per_camera"] = _per_camera(bucket["per_seed"])
    return {
        "run": str(run),
        "argv": meta["argv"][1:],
        "manifest": meta["manifest"],
        "backbone_config": meta.get("backbone_config"),
        "backbone": meta.get("backbone"),
        "timings_s": meta.get("timings_s"),
        "seeds": meta.get("seeds"),
        "versions": meta.get("versions"),
        "report_split": stream["report_split"],
        "report_episodes": stream["report_episodes"],
        "report_collision_events": stream["report_collision_events"],
        "horizon_s": stream["horizon_s"],
        "threshold_rule": stream["config"]["rule"],
        "variants": variants,
    }


def _num(stat: dict | None, digits: int = 3) -> str:
    if not stat or stat.get("mean") is None:
        return "n/a"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def table(doc: dict) -> str:
    lines = ["| run | variant | events | window AUC | window AP | episode AUC | FA / min |",
             "|---|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    for name, rec in doc["runs"].items():
        for variant, v in rec["variants"].items():
            m = v["mean_std"]
            lines.append(
                f"| {name} | {variant} | {rec['report_collision_events']} | "
                f"{_num(m.get('window_auc'))} | {_num(m.get('window_ap'))} | "
                f"{_num(m.get('episode_auc'))} | {_num(m.get('false_alarms_per_min'), 2)} |"
            )
    cameras = [
        f"| {name} | {variant} | {camera} | {c['n_collision_events']} | "
        f"{_num(c['window_auc'])} | {_num(c['window_ap'])} | {_num(c['episode_auc'])} | "
        f"{_num(c['false_alarms_per_min'], 2)} |"
        for name, rec in doc["runs"].items()
        for variant, v in rec["variants"].items()
        for camera, c in v.get("per_camera", {}).items()
    ]
    if cameras:
        lines += ["", "| run | variant | camera | events | window AUC | window AP | episode AUC "
                  "| FA / min |", "|---|---|---|---:|---:|---:|---:|---:|", *cameras]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="NAME=RUN")
    parser.add_argument("--what", required=True, help="what the runs compare (recorded)")
    parser.add_argument("--machine", default="", help="the machine and its load (recorded)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here")
    args = parser.parse_args(argv)
    runs, collections = {}, {}
    for item in args.runs:
        name, sep, path = item.partition("=")
        if not sep or not name:
            parser.error(f"expected NAME=RUN, got {item!r}")
        run = Path(path)
        if not (run / "run.json").is_file() or not (run / "metrics.json").is_file():
            parser.error(f"{run}: not a finished `vlaad train` run (run.json, metrics.json)")
        runs[name] = summarize(run)
        config = Path(runs[name]["manifest"]).parent / "collect_config.json"
        if config.is_file():
            collections[runs[name]["manifest"]] = json.loads(config.read_text())
    doc = {
        "what": args.what,
        "machine": args.machine,
        "git_head": git_head(),
        "python": platform.python_version(),
        "command": ["benchmarks/summarize_scorer_runs.py", *(argv or sys.argv[1:])],
        "collections": collections,
        "runs": runs,
    }
    if args.out is not None:
        atomic_write_json(args.out, doc, indent=2)
    print(table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
