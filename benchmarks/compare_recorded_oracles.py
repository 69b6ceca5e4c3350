"""Which privileged oracle would a frames-only scorer have to match? Recorded oracles, compared.

Each collection is the same shards recorded with another oracle (`vlaad collect --record-oracle
SPEC`); this scores each recorded risk exactly as the streaming evaluation scores the oracle
reference row of a `vlaad train` run (`streaming_eval.oracle_streaming`: thresholds chosen on
validation, figures on the test split), with no scorer and no embedding, so it takes seconds::

    ./run python benchmarks/compare_recorded_oracles.py cv=L/manifest.jsonl \
        brake=LB/manifest.jsonl --out docs/results/scorer-recorded-oracles.json

``NAME=A/manifest.jsonl+B/manifest.jsonl`` scores the mean of two recordings of the same shards
(what ``--record-oracle SPEC_A+SPEC_B`` records). Printed: one row per name, overall and per
scenario. The result file records each collection's config (its oracle spec included), the
command, the git head and the versions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.pipeline.report import git_head, versions
from vlaad_plugin.training.cache import load_manifest
from vlaad_plugin.training.streaming_eval import ORACLE_ROW, StreamingConfig, oracle_streaming

__all__ = ["compare", "main", "mean_records", "scenario_table", "table"]

FIGURES = ("window_auc", "window_ap", "episode_auc", "tta_at_recall_s", "peak_within_tol",
           "false_alarms_per_min", "threshold", "n_collision_events", "n_collision_free",
           "n_positive_windows", "n_windows")  # fmt: skip


def _figures(m: dict) -> dict:
    return {k: m[k] for k in FIGURES}


def mean_records(manifests: list[Path]) -> list:
    """The first manifest's records with, per clip, the mean of every manifest's recorded oracle
    risk: the same shards recorded with other oracles, scored as one (what ``vlaad collect
    --record-oracle A+B`` records). A ValueError when the collections' clips differ."""
    loaded = [load_manifest(m).records for m in manifests]
    ids = [r.clip_id for r in loaded[0]]
    for m, records in zip(manifests[1:], loaded[1:], strict=True):
        if [r.clip_id for r in records] != ids:
            raise ValueError(f"{m}: not the clips of {manifests[0]} (collect the same shards)")
    out = []
    for group in zip(*loaded, strict=True):
        risks = [(r.meta or {}).get("oracle_risk") for r in group]
        if any(not isinstance(k, list) for k in risks):
            raise ValueError(
                f"clip {group[0].clip_id!r}: no recorded oracle risk in every manifest"
            )
        mean = np.mean(np.asarray(risks, dtype=np.float64), axis=0)  # (frames,)
        out.append(
            dataclasses.replace(group[0], meta={**group[0].meta, "oracle_risk": mean.tolist()})
        )
    return out


def compare(manifests: list[Path], config: StreamingConfig) -> dict:
    """One oracle row (the mean of the manifests' recorded risks when several): the validation
    figures and the test figures, overall and per scenario."""
    records = mean_records(manifests)
    test, _ = oracle_streaming(records, config)
    val, _ = oracle_streaming(records, config.replace(report_split=config.threshold_split))
    row = test["variants"][ORACLE_ROW]["per_seed"][0]
    specs = []
    for m in manifests:
        collect = m.parent / "collect_config.json"
        specs.append(json.loads(collect.read_text()) if collect.is_file() else {})
    return {
        "manifests": [str(m) for m in manifests],
        "oracles": [spec.get("oracle", "") for spec in specs],
        "collect_configs": specs,
        "horizon_s": test["horizon_s"],
        "report_split": test["report_split"],
        "val": _figures(val["variants"][ORACLE_ROW]["per_seed"][0]["overall"]),
        "test": _figures(row["overall"]),
        "test_per_scenario": {k: _figures(v) for k, v in row["per_scenario"].items()},
    }


def _n(value: float, digits: int = 3) -> str:
    return "n/a" if value != value else f"{value:.{digits}f}"  # NaN: one class only


def table(doc: dict) -> str:
    """Markdown: val / test window AUC and AP, then the test split's other figures."""
    lines = [
        "| oracle | val window AUC / AP | test window AUC / AP | episode AUC | TTA@R80 s | "
        "peak ±1 s | false alarms / min |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in doc["oracles"].items():
        v, t = r["val"], r["test"]
        if r["report_split"] != doc["streaming_config"]["report_split"]:  # no test episodes
            name = f"{name} (no test split: reported on {r['report_split']})"
        lines.append(
            f"| {name} | {_n(v['window_auc'])} / {_n(v['window_ap'])} | {_n(t['window_auc'])} / "
            f"{_n(t['window_ap'])} | {_n(t['episode_auc'])} | {_n(t['tta_at_recall_s'], 2)} | "
            f"{_n(t['peak_within_tol'], 2)} | {_n(t['false_alarms_per_min'], 2)} |"
        )
    return "\n".join(lines)


def scenario_table(doc: dict) -> str:
    """Markdown: the test split's window AUC / AP and false alarms per oracle and scenario."""
    lines = ["| oracle | scenario | events | window AUC | window AP | false alarms / min |",
             "|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for name, r in doc["oracles"].items():
        for scenario, m in r["test_per_scenario"].items():
            lines.append(
                f"| {name} | {scenario} | {m['n_collision_events']} | {_n(m['window_auc'])} | "
                f"{_n(m['window_ap'])} | {_n(m['false_alarms_per_min'], 2)} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "manifests", nargs="+", metavar="NAME=MANIFEST[+MANIFEST...]", help="several: their mean"
    )
    parser.add_argument("--horizon-s", type=float, default=None, help="H (default: from data)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here")
    args = parser.parse_args(argv)
    config = StreamingConfig(horizon_s=args.horizon_s)
    oracles = {}
    for item in args.manifests:
        name, sep, path = item.partition("=")
        if not sep or not name:
            parser.error(f"expected NAME=MANIFEST[+MANIFEST...], got {item!r}")
        try:
            oracles[name] = compare([Path(m) for m in path.split("+")], config)
        except (ValueError, FileNotFoundError) as err:
            parser.error(f"{path}: {err}")
    doc = {
        "what": "recorded oracles scored as the streaming evaluation's oracle reference row",
        "command": ["benchmarks/compare_recorded_oracles.py", *(argv or sys.argv[1:])],
        "git_head": git_head(),
        "versions": versions(),
        "streaming_config": config.to_dict(),
        "oracles": oracles,
    }
    print(table(doc), scenario_table(doc), sep="\n\n")
    if args.out is not None:
        atomic_write_json(args.out, doc, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
