"""Does the token warn in closed loop? The warning of each shield risk, split, from a demo run.

    ./run python benchmarks/closedloop_warning.py RUN [RUN ...] [--out FILE.json]

RUN is a `vlaad demo` run directory with shield rows (``--rows baseline_shield,
baseline_oracle_shield``). For each risk the shields watched, on the episodes it watched (the
pretrained policy on the calibration routes: ``eval/calibration_records.json``; the shield rows
on the evaluation routes: ``eval/diagnosis_records.json``), prints the per-tick AUC / AP against
"a collision within 3 s" (`vlaad_plugin.closedloop.shield_metrics.warning_summary`):

- ``all ticks``: as results.json records it;
- ``full window``: only the ticks from the token's first full window on (the K-th frame, at
  tick ``(K - 1) * frame_stride``; before it, warm-up pads the window with the first frame);
- ``vehicle`` / ``off road``: only the episodes whose contacts are all with another road user
  (vehicle, pedestrian) / all off road or with the layout, and the ones without a contact.

Nothing is simulated: the records are the run's. ``--out`` writes the figures with the runs'
commands and versions.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.shield_metrics import horizon_ticks, warning_summary
from vlaad_plugin.config import ScorerConfig

CONTACTS = {"vehicle": ("vehicle", "pedestrian"), "off road": ("offroad", "layout")}
"""The contact groups the split keeps apart (`vlaad_plugin.closedloop.metrics.COLLISION_TYPES`)."""
SOURCES = (  # (label, records file, row or None, trace name)
    ("token, calibration", "calibration_records.json", None, "token"),
    ("oracle, calibration", "calibration_records.json", None, "oracle"),
    ("token, evaluation", "diagnosis_records.json", "baseline_shield", "risk"),
    ("oracle, evaluation", "diagnosis_records.json", "baseline_oracle_shield", "risk"),
)


def only_contacts(records: Sequence[Mapping[str, Any]], kinds: Sequence[str]) -> list[dict]:
    """The records whose contacts are all of ``kinds`` (those without a contact included)."""
    other = {t for group in CONTACTS.values() for t in group} - set(kinds)
    return [dict(r) for r in records if not any(i["type"] in other for i in r["infractions"])]


def run_warnings(run: Path) -> dict[str, Any]:
    """Every source's warning in every split, for one run directory."""
    results = json.loads((run / "results.json").read_text())
    rollout = results["config"]["rollout"]
    scorer = json.loads((run / "scorers" / "vlaad_mil" / "config.json").read_text())
    full_from = (ScorerConfig.from_dict(scorer["config"]).num_frames - 1) * rollout["frame_stride"]
    horizon = horizon_ticks(rollout["control_hz"])
    out: dict[str, Any] = {
        "command": results["config"]["command"],
        "versions": results["versions"],
        "full_window_from_tick": full_from,
        "horizon_ticks": horizon,
        "sources": {},
    }
    for label, name, row, trace in SOURCES:
        data = json.loads((run / "eval" / name).read_text())
        records = data if row is None else data.get(row)
        if not records:
            continue
        splits = {
            "all ticks": warning_summary(records, trace, horizon),
            "full window": warning_summary(records, trace, horizon, from_tick=full_from),
        }
        for group, kinds in CONTACTS.items():
            splits[group] = warning_summary(only_contacts(records, kinds), trace, horizon)
        out["sources"][label] = splits
    return out


def table(runs: Mapping[str, Mapping[str, Any]]) -> str:
    splits = ("all ticks", "full window", *CONTACTS)
    lines = [
        "| run | risk, episodes | " + " | ".join(splits) + " |",
        "|---|---|" + "---:|" * len(splits),
    ]
    for run, result in runs.items():
        for label, by_split in result["sources"].items():
            cells = []
            for split in splits:
                w = by_split[split]
                auc = "n/a" if w["auc"] is None else f"{w['auc']:.3f}"
                cells.append(f"{auc} ({w['positives']} / {w['ticks']})")
            lines.append(f"| {run} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="vlaad demo run directories")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    runs = {}
    for run in args.runs:
        if not (run / "eval" / "calibration_records.json").is_file():
            parser.error(f"{run}: no eval/calibration_records.json (a run with shield rows?)")
        runs[run.name] = run_warnings(run)
    print("AUC (positive / scored ticks), per-tick risk vs a collision within the horizon\n")
    print(table(runs))
    if args.out is not None:
        command = " ".join(["python benchmarks/closedloop_warning.py", *argv])
        atomic_write_json(
            args.out, {"format": "vlaad-closedloop-warning", "command": command, "runs": runs}
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
