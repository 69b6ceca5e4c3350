"""Merge `bench_cameras.py` result files made on the same episodes; mean ± sd per scorer group.

    ./run python benchmarks/summarize_cameras.py A.json B.json C.json \
        --group letterbox=highway-cameras,mixed_s1,letterbox_s2 --group fold=fold_s0,fold_s1,fold_s2 \
        --out docs/results/cameras-matched.json

The files must come from the same episodes (drivers, lapses, seeds, frame counts, horizon, own
render size); anything else is refused, since the scorers would not be compared on equal terms.
``--concat`` instead joins the files of one benchmark split across processes by renders
(``bench_cameras.py --stock-envs ...``, ``--episodes 0`` for the stock envs only): the same
scorers, disjoint renders, one result file as a single run would have written it.
Written: every scorer's renders as each file recorded them, the commands and versions of the
files, and per group and render the mean and sample std over the group's scorers of the
pre-impact AUC and AP (each scorer once: a group is e.g. one recipe's backbone seeds). Printed: a
markdown table, one row per render, AUC / AP per scorer and per group.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.training.metrics import mean_std

SAME = ("drivers", "lapse", "seeds", "horizon_s", "own_render_size", "episodes")
"""What two result files must share to be merged (``episodes``: per-render episode and crash
counts, read from the renders)."""


def _episodes(result: dict) -> dict:
    """Per render, (episodes, crashes) of the first scorer: the episodes every scorer ran on."""
    renders = next(iter(result["scorers"].values()))["renders"]
    return {name: (r["episodes"], r["crashes"]) for name, r in renders.items()}


def _key(result: dict, field: str):
    return _episodes(result) if field == "episodes" else result.get(field)


def merge(results: list[dict], groups: dict[str, list[str]]) -> dict:
    """One record of the scorers of ``results`` (same episodes) and each group's mean / sd."""
    first = results[0]
    for other in results[1:]:
        differ = [f for f in SAME if _key(other, f) != _key(first, f)]
        if differ:
            raise ValueError(f"the result files ran on different episodes ({differ} differ)")
    scorers: dict[str, dict] = {}
    for result in results:
        for name, scorer in result["scorers"].items():
            if name in scorers:
                raise ValueError(f"scorer {name!r} is in more than one file")
            scorers[name] = scorer
    summary: dict[str, dict] = {}
    for group, names in groups.items():
        missing = [n for n in names if n not in scorers]
        if missing:
            raise ValueError(f"--group {group}: no scorer {missing} in the files {sorted(scorers)}")
        summary[group] = {"scorers": names, "renders": {}}
        for render in scorers[names[0]]["renders"]:
            cell = {}
            for figure in ("pre_impact_auc", "pre_impact_ap"):
                mean, std = mean_std([scorers[n]["renders"][render][figure] for n in names])
                cell[figure] = {"mean": mean, "std": std}
            summary[group]["renders"][render] = cell
    return {
        "what": "bench_cameras.py result files merged (same episodes); mean / sample std per group",
        **{f: first.get(f) for f in SAME if f != "episodes"},
        "files": [
            {"command": r["command"], "versions": r["versions"], "seconds": r["seconds"]}
            for r in results
        ],  # fmt: skip
        "scorers": scorers,
        "groups": summary,
    }


def concat(results: list[dict]) -> dict:
    """One `bench_cameras.py` result from files holding disjoint renders of the same scorers."""
    first = results[0]
    for other in results[1:]:
        differ = [f for f in ("drivers", "lapse", "horizon_s", "own_render_size")
                  if other.get(f) != first.get(f)]  # fmt: skip
        if set(other["scorers"]) != set(first["scorers"]):
            differ.append("scorers")
        if differ:
            raise ValueError(f"--concat: the files differ in {differ}")
    seeds: dict[str, list] = {}
    scorers = {name: {**s, "renders": {}} for name, s in first["scorers"].items()}
    for result in results:
        renders = next(iter(result["scorers"].values()))["renders"]
        worlds = {"sim" if r.startswith("vlaad_plugin.sim") else "stock" for r in renders}
        for world in worlds:
            if seeds.setdefault(world, result["seeds"][world]) != result["seeds"][world]:
                raise ValueError(f"--concat: the files ran different {world} seeds")
        for name, scorer in result["scorers"].items():
            overlap = set(scorer["renders"]) & set(scorers[name]["renders"])
            if overlap:
                raise ValueError(f"--concat: renders {sorted(overlap)} are in more than one file")
            scorers[name]["renders"].update(scorer["renders"])
    return {
        "command": [r["command"] for r in results],
        **{f: first.get(f) for f in ("horizon_s", "own_render_size", "drivers", "lapse")},
        "stock_envs": [e for r in results for e in r.get("stock_envs", [])],
        "seeds": seeds,
        "versions": first["versions"],
        "scorers": scorers,
        "seconds": sum(r["seconds"] for r in results),
    }


def _num(value) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def table(merged: dict) -> str:
    """Markdown: one row per render; AUC [95 % CI] / AP per scorer, then mean ± sd AUC per group."""
    scorers, groups = merged["scorers"], merged["groups"]
    renders = next(iter(scorers.values()))["renders"]
    head = ["render", "episodes", "crashes", *scorers, *(f"{g}: mean ± sd" for g in groups)]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for render, r in renders.items():
        cells = [render, str(r["episodes"]), str(r["crashes"])]
        for s in scorers.values():
            x = s["renders"][render]
            ci = x.get("pre_impact_auc_ci95")
            ci = f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""
            cells.append(f"{_num(x['pre_impact_auc'])}{ci} / {_num(x['pre_impact_ap'])}")
        for g in groups.values():
            auc = g["renders"][render]["pre_impact_auc"]
            cells.append(f"{_num(auc['mean'])} ± {_num(auc['std'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+", type=Path, help="bench_cameras.py --out files")
    parser.add_argument("--group", action="append", default=[], metavar="NAME=S1,S2,...",
                        help="scorers to average (e.g. one recipe's backbone seeds)")  # fmt: skip
    parser.add_argument("--concat", action="store_true",
                        help="join one benchmark's files split by renders (same scorers)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=None, help="write the merged record here")
    args = parser.parse_args(argv)
    groups = {}
    for item in args.group:
        name, sep, members = item.partition("=")
        if not sep or not members:
            parser.error(f"--group: expected NAME=S1,S2,..., got {item!r}")
        groups[name] = [m.strip() for m in members.split(",") if m.strip()]
    results = [json.loads(p.read_text()) for p in args.files]
    try:
        if args.concat:
            joined = concat(results)
            if args.out:
                atomic_write_json(args.out, joined, indent=2)
            results = [joined]
        merged = merge(results, groups)
    except (ValueError, KeyError, StopIteration) as err:
        print(f"summarize_cameras: error: {err}", file=sys.stderr)
        return 2
    print(table(merged))
    if args.out and not args.concat:
        atomic_write_json(args.out, merged, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
