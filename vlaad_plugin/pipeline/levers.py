"""``vlaad levers``: the lever table of issue 15, measured on a finished run's routes.

Which change of the fine-tuning recipe lets a risk input pay off? Given a finished ``vlaad demo``
run directory, each *lever* fine-tunes its rows again from the run's pretrained checkpoint, with
the run's fine-tuning set (same states, order, seed and epochs unless the lever is the set or
the epochs itself), and evaluates them on the run's evaluation routes and seeds
(``results.json``'s)::

    vlaad levers --run runs/demo-quick --out runs/levers \\
        --levers lr100:oracle,lr10:oracle,lr100:mil,lr10:mil,logit:mil,set4x

The run directory is only read; everything goes to ``--out``: the lever checkpoints, the larger
fine-tuning sets, each cell's records, ``stages.json`` (a finished cell is not run again, writes
are atomic), ``levers.json`` (format `FORMAT`: config, seed, versions, every per-episode record,
the paired tests) and ``levers.md`` (the table, `lever_results.lever_table`). ``--publish FILE``
writes the records without per-tick traces (as ``vlaad report`` does) for ``docs/results``.

``--fresh-routes N`` evaluates on routes nobody has seen instead: the preset's ``n_routes`` routes
over the run's held-out configurations seeded from N, the run's episode seeds. The run's own rows
are then first evaluated there from its checkpoints, so each test stays route-paired; such an
``--out`` holds those routes only (another N, or none, needs another directory).

The levers and their rows: `vlaad_plugin.pipeline.lever_spec` (``--levers``' spelling).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import torch

from vlaad_plugin import recipes
from vlaad_plugin._io import atomic_write_json, atomic_write_text
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.rollout import RolloutConfig, evaluate
from vlaad_plugin.closedloop.routes import Route, make_routes
from vlaad_plugin.executors import LocalExecutor
from vlaad_plugin.pipeline.lever_results import (
    FORMAT,
    PAPER,
    comparisons,
    lever_table,
    publish_levers,
)
from vlaad_plugin.pipeline.lever_spec import ATOMS, LEVER_ROWS, Lever, merged, parse_levers
from vlaad_plugin.pipeline.presets import PipelinePreset
from vlaad_plugin.pipeline.report import versions
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pipeline.stages import scorer_dirs
from vlaad_plugin.recipes.base import StageContext
from vlaad_plugin.recipes.diagnosis import (
    PLACEBO_DONOR_ROW,
    SwappedTokenAgentFactory,
    write_placebo_traces,
)

__all__ = ["add_arguments", "measure_levers", "run"]

# the run's rows the table shows beside the levers' (copied, never re-run)
_REFERENCE_ROWS = (
    "baseline",
    "finetune_no_token",
    "finetune_vlaad_mil",
    "finetune_oracle",
    "finetune_placebo",
)


def _cells(levers: Sequence[Lever]) -> list[tuple[Lever, str]]:
    return [(lv, row) for lv in levers for row in lv.rows]


@dataclass(frozen=True)
class _Run:
    """What the levers read of a finished run directory."""

    root: Path
    results: dict[str, Any]
    preset: PipelinePreset
    recipe: Any

    @classmethod
    def load(cls, root: str | os.PathLike) -> _Run:
        root = Path(root)
        paths = [root / "results.json", root / "stages.json"]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"--run {root}: not a finished vlaad demo run ({missing})")
        results = json.loads(paths[0].read_text())
        state = json.loads(paths[1].read_text())
        for stage in ("pretrain", "finetune_data", "evaluate"):
            if stage not in state:
                raise ValueError(f"--run {root}: its {stage!r} stage has not finished")
        recipe = recipes.get(results.get("policy", recipes.DEFAULT_RECIPE))
        if not hasattr(recipe, "finetune_rows"):
            raise ValueError(
                f"--run {root}: the levers are implemented for --policy tfpp, not {recipe.name!r}"
            )
        return cls(root, results, PipelinePreset.from_dict(state["_preset"]), recipe)

    def records(self, row: str) -> list[dict[str, Any]]:
        if row not in self.results["rows"]:
            raise ValueError(
                f"--run {self.root}: no {row!r} row in results.json (run vlaad demo --rows "
                "finetune_oracle first for the oracle reference)"
            )
        return self.results["rows"][row]


def _context(run: _Run, out: RunDir, lever: Lever, executor: Any, progress: bool, log):
    """The recipe's stage context for one lever: the run's pretrained checkpoint and scorers, the
    lever's recipe and set, its own checkpoint folders under ``--out``."""
    p = run.preset
    preset = p.replace(
        risk_lr_scale=lever.risk_lr_scale,
        risk_input=lever.risk_input,
        risk_history=lever.risk_history,
        policy_frames=lever.policy_frames,
        finetune_demo_episodes=p.finetune_demo_episodes * lever.set_scale,
        dagger_episodes=p.dagger_episodes * lever.set_scale * lever.dagger_scale,
        dagger_seconds=p.dagger_seconds * lever.dagger_seconds_scale,
        finetune_epochs=p.finetune_epochs * lever.epoch_scale,
        finetune_seed_offset=p.finetune_seed_offset + lever.seed_offset,
        risk_weight=lever.risk_weight,
        rows=(),
    )
    suffix = run.recipe.dir_suffix
    data_dir = run.root / f"policy_data{suffix}"
    if lever.own_set:
        data_dir = out.root / "data" / lever.data_name
    policy_dirs = {row: out.root / "policies" / lever.name / row for row, _ in LEVER_ROWS.values()}
    if not lever.pretrains:  # (a frame lever's own checkpoint: policies/<lever>/baseline)
        policy_dirs["baseline"] = run.root / f"policies{suffix}" / "pretrained"
    config = run.results["config"]
    return StageContext(
        root=out.root,
        preset=preset,
        stage=out.stage,
        info=out.info,
        train_configs=list(config["train_configs"]),
        frame_size=int(config["frame_size"]),
        scorer_dirs=scorer_dirs(run.root),
        policy_dirs=policy_dirs,
        data_dir=data_dir,
        executor=executor,
        progress=progress,
        seed=int(config["seed"]),
        log=log,
    )


def _row_factory(run: _Run, policy_dir: Path, source: str | None, ev: Mapping[str, Any]) -> Any:
    """The agent factory of a checkpoint driven with a risk source (`LEVER_ROWS`' second item)."""
    policy = str(Path(policy_dir).resolve())
    if source is None:
        return run.recipe.agent_factory(policy, None)
    mil = str(scorer_dirs(run.root)["vlaad_mil"].resolve())
    inner = run.recipe.agent_factory(policy, mil)
    if source == "vlaad_mil":
        return inner
    traces = None
    if source == "placebo":  # the VLAAD-MIL row's traces on these routes, deranged
        traces = str(Path(ev["out"]) / "eval" / "placebo_traces.json")
        write_placebo_traces(ev["donor"](), traces, int(run.results["config"]["seed"]))
    return SwappedTokenAgentFactory(inner, source, traces)


def _factory(run: _Run, ctx: StageContext, row: str, ev: Mapping[str, Any]) -> Any:
    run_row, source = LEVER_ROWS[row]
    return _row_factory(run, ctx.policy_dirs[run_row], source, ev)


def _file_name(cell: str) -> str:
    return cell.replace("/", "__").replace("+", "_") + ".json"


def _run_cell(
    run: _Run, out: RunDir, lever: Lever, row: str, ev: dict, pool, progress, log
) -> None:
    """Fine-tune and evaluate one cell (each a cached stage of ``out``)."""
    ctx = _context(run, out, lever, pool, progress, log)
    if lever.own_set:
        out.stage(f"data {lever.data_name}", lambda: run.recipe.finetune_data(ctx))
    demos = run.root / f"policy_data{run.recipe.dir_suffix}"
    if lever.pretrains:  # the run's demonstrations, recipe and seed; its own policy config
        pretrain_ctx = replace(ctx, data_dir=demos)
        out.stage(f"pretrain {lever.name}", lambda: run.recipe.pretrain(pretrain_ctx))
    run_row, source = LEVER_ROWS[row]
    cell = lever.cell(row)
    if lever.pretrains_each:  # pretok: this row's own checkpoint, its risk from the first step
        own = out.root / "policies" / lever.name / f"pretrained_{row}"
        ctx = replace(ctx, policy_dirs={**ctx.policy_dirs, "baseline": own})
        pretrain_ctx = replace(ctx, data_dir=demos)
        out.stage(
            f"pretrain {cell}",
            lambda: run.recipe.pretrain(pretrain_ctx, source, same_masks=True),
        )
    if lever.sets_each:  # selfdagger: that checkpoint, with its risk, drives the DAgger episodes
        ctx = replace(ctx, data_dir=out.root / "data" / lever.name / row)
        driver = _row_factory(run, ctx.policy_dirs["baseline"], source, ev)
        out.stage(f"data {cell}", lambda: run.recipe.finetune_data(ctx, driver))
    if row != "baseline":
        out.stage(f"finetune {cell}", lambda: run.recipe.finetune_rows(ctx, [(run_row, source)]))
    _evaluate_stage(out, cell, lambda: _factory(run, ctx, row, ev), ev, pool, progress)


def _reference_rows(run: _Run) -> list[str]:
    """The run's rows the table shows beside the levers' (`_REFERENCE_ROWS` it has)."""
    return [r for r in _REFERENCE_ROWS if r in run.results["rows"]]


def _evaluate_stage(out: RunDir, name: str, factory: Callable[[], Any], ev, pool, progress):
    """Evaluate one row on ``ev``'s routes and seeds as the cached stage ``evaluate <name>``; its
    records go to ``eval/<name>.json``, which this returns."""
    path = out.root / "eval" / _file_name(name)

    def evaluate_row() -> dict[str, Any]:
        records = evaluate(
            {name: factory()},
            ev["routes"],
            ev["seeds"],
            ev["rollout"],
            executor=pool,
            progress=progress,
        )[name]
        atomic_write_json(path, records)
        return {"episodes": len(records), "records": str(path.relative_to(out.root))}

    out.stage(f"evaluate {name}", evaluate_row)
    return path


def _reference_records(run: _Run, out: RunDir, ev: dict[str, Any], pool, progress) -> dict:
    """``paper/<row>`` -> its records: the run's own or, on fresh routes, evaluated there from
    the run's checkpoints (each a cached stage of ``out``; the VLAAD-MIL row evaluated first, as
    the placebo's donor), in `_REFERENCE_ROWS`' order."""
    rows = _reference_rows(run)
    if ev["fresh"] is None:
        return {f"{PAPER}/{r}": run.records(r) for r in rows}
    sources = {run_row: source for run_row, source in LEVER_ROWS.values()}
    policies = run.root / f"policies{run.recipe.dir_suffix}"
    records: dict[str, list[dict[str, Any]]] = {}
    ev["donor"] = lambda: records[f"{PAPER}/{PLACEBO_DONOR_ROW}"]
    for row in sorted(rows, key=lambda r: r != PLACEBO_DONOR_ROW):  # the donor first
        policy = policies / ("pretrained" if row == "baseline" else row)
        name = f"{PAPER}/{row}"
        factory = partial(_row_factory, run, policy, sources[row], ev)
        path = _evaluate_stage(out, name, factory, ev, pool, progress)
        records[name] = json.loads(path.read_text())
    return {f"{PAPER}/{r}": records[f"{PAPER}/{r}"] for r in rows}


def _reference(run: _Run) -> dict[str, dict[str, Any]]:
    """The run's own risk rows' weight movement (the paper recipe), for the table."""
    out = {}
    for row in _REFERENCE_ROWS:
        path = run.root / f"policies{run.recipe.dir_suffix}" / row
        if row in run.results["rows"] and path.is_dir():
            moved = run.recipe.risk_movement(path)
            if moved is not None:
                out[f"{PAPER}/{row}"] = {"finetune": {"risk_movement": moved}}
    return out


def _build(run: _Run, levers: Sequence[Lever], rows, cells, out: RunDir, ev, command) -> dict:
    summary = {name: aggregate(records) for name, records in rows.items()}
    return {
        "format": FORMAT,
        "version": 1,
        "policy": run.results.get("policy", "tfpp"),
        "preset": run.preset.name,
        "run": str(run.root.resolve()),
        "command": command,
        "levers": [lv.to_dict() for lv in levers],
        "cells": cells,
        "reference": _reference(run),
        "rows": rows,
        "summary": summary,
        "comparisons": comparisons(rows, cells),
        "routes": [r.to_dict() for r in ev["routes"]],
        "fresh_routes": ev["fresh"],
        "seeds": run.results["seeds"],
        "seed": run.results["config"]["seed"],
        "config": {
            "preset": run.preset.to_dict(),
            "rollout": run.results["config"]["rollout"],
            "run_finetune_data": run.results["config"].get("finetune_data"),
            "stage_seconds": out.seconds(),
        },
        "versions": versions(),
    }


def _open_out(run: _Run, out_dir, levers: Sequence[Lever], fresh: int | None, log) -> tuple:
    """The output run directory, and every lever it holds (earlier calls' merged with these)."""
    out_root = Path(out_dir).resolve()
    if out_root == run.root.resolve():
        raise ValueError("--out must not be the --run directory (the run's rows stay untouched)")
    state_path = out_root / "stages.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    if state.get("_run", str(run.root.resolve())) != str(run.root.resolve()):
        raise ValueError(f"--out {out_root} holds levers of another run ({state['_run']})")
    # (a directory written before fresh routes existed holds the run's routes)
    recorded = state.get("_fresh_routes") if "_levers" in state else fresh
    if recorded != fresh:
        raise ValueError(
            f"--out {out_root} holds levers evaluated on other routes (--fresh-routes "
            f"{recorded}, asked {fresh}); use another --out"
        )
    held = merged([Lever.from_dict(d) for d in state.get("_levers", [])], levers)
    names = [
        f"{kind} {lv.cell(r)}"
        for lv, r in _cells(held)
        for kind in ("finetune", "evaluate")
        if (kind, r) != ("finetune", "baseline")  # a checkpoint of its own: pretrained
    ]
    data = sorted({f"data {lv.data_name}" for lv in held if lv.own_set})
    data += [f"data {lv.cell(r)}" for lv, r in _cells(held) if lv.sets_each]
    pretrained = [f"pretrain {lv.name}" for lv in held if lv.pretrains]
    pretrained += [f"pretrain {lv.cell(r)}" for lv, r in _cells(held) if lv.pretrains_each]
    reference = [f"evaluate {PAPER}/{r}" for r in _reference_rows(run)] if fresh is not None else []
    out = RunDir(out_root, run.preset, [*reference, *data, *pretrained, *names], None, log)
    out.state.update(
        _run=str(run.root.resolve()),
        _levers=[lv.to_dict() for lv in held],
        _fresh_routes=fresh,
    )
    out.save()
    return out, held


def _cell_data(out: RunDir, lever: Lever, row: str) -> Any:
    """The info of the set a cell fine-tuned on (``"run"``: the run's)."""
    if lever.sets_each:
        return out.info(f"data {lever.cell(row)}")
    return out.info(f"data {lever.data_name}") if lever.own_set else "run"


def _cell_meta(out: RunDir, lever: Lever, row: str) -> dict[str, Any]:
    cell = lever.cell(row)
    trained = (
        out.info(f"pretrain {lever.name}")
        if row == "baseline"
        else out.info(f"finetune {cell}")[LEVER_ROWS[row][0]]
    )
    return {
        "lever": lever.name,
        "row": row,
        "control": lever.control() if row not in ("no_token", "baseline") else cell,
        "paper_row": f"{PAPER}/{LEVER_ROWS[row][0]}",  # a set or frame lever: its whole effect
        "finetune": trained,
        "data": _cell_data(out, lever, row),
        **({"pretrain": out.info(f"pretrain {cell}")} if lever.pretrains_each else {}),
    }


def measure_levers(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    levers: Sequence[Lever],
    *,
    workers: int = 2,
    executor: Any = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    command: str = "",
    fresh_routes: int | None = None,
) -> dict[str, Any]:
    """Fine-tune and evaluate the cells of ``levers`` into ``out_dir``, in order (cells finished
    there before are not run again); returns the results object of every finished cell there
    (also written to ``out_dir / "levers.json"`` and, as `lever_table`, ``levers.md``).

    With ``fresh_routes=N`` everything is evaluated on routes nobody has seen instead of the
    run's: ``n_routes`` routes over the run's held-out configurations seeded from N
    (`make_routes`), the run's episode seeds; the run's reference rows are first evaluated there
    from its own checkpoints (stages ``evaluate paper/<row>``), so every test stays paired.
    """
    if fresh_routes is not None and (isinstance(fresh_routes, bool) or fresh_routes < 0):
        raise ValueError(f"fresh_routes: expected None or an int >= 0, got {fresh_routes!r}")
    run = _Run.load(run_dir)
    out, held = _open_out(run, out_dir, levers, fresh_routes, log)
    pool = executor if executor is not None else LocalExecutor(int(workers))
    routes = [Route.from_dict(r) for r in run.results["routes"]]
    if fresh_routes is not None:
        routes = make_routes(
            run.results["config"]["held_out_configs"],
            run.preset.n_routes,
            duration_s=run.preset.route_seconds,
            seed_base=int(fresh_routes),
        )
    ev: dict[str, Any] = {
        "routes": routes,
        "seeds": list(run.results["seeds"]),
        "rollout": RolloutConfig.from_dict(run.results["config"]["rollout"]),
        "fresh": fresh_routes,
        "out": out.root,
    }
    rows = _reference_records(run, out, ev, pool, progress)
    ev["donor"] = lambda: rows[f"{PAPER}/{PLACEBO_DONOR_ROW}"]  # (these routes' MIL records)
    for lever, row in _cells(levers):
        _run_cell(run, out, lever, row, ev, pool, progress, log)
    cells: dict[str, dict[str, Any]] = {}
    for lever, row in _cells(held):  # this call's and the earlier calls' finished cells
        cell = lever.cell(row)
        if out.done(f"evaluate {cell}"):
            rows[cell] = json.loads((out.root / "eval" / _file_name(cell)).read_text())
            cells[cell] = _cell_meta(out, lever, row)
    results = _build(run, held, rows, cells, out, ev, command)
    atomic_write_json(out.root / "levers.json", results)
    atomic_write_text(out.root / "levers.md", lever_table(results) + "\n")
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``vlaad levers``."""
    parser.add_argument("--run", type=Path, required=True, help="a finished vlaad demo run dir")
    parser.add_argument("--out", type=Path, required=True, help="where the lever rows go")
    parser.add_argument(
        "--levers",
        required=True,
        help=f"comma list of ATOM[+ATOM][:ROW[+ROW]]; atoms {list(ATOMS)}, rows "
        f"{list(LEVER_ROWS)} (e.g. lr100:oracle,logit:mil,set4x)",
    )
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--publish", type=Path, default=None, help="also write FILE (docs/results)")
    parser.add_argument(
        "--fresh-routes",
        type=int,
        default=None,
        metavar="N",
        help="evaluate on n_routes fresh routes seeded from N instead of the run's (its "
        "reference rows re-evaluated there from its checkpoints); its own --out",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run ``vlaad levers``; returns the exit status."""
    try:
        levers = parse_levers(args.levers)
        if args.workers < 1 or args.threads < 1:
            raise ValueError("--workers and --threads: expected ints >= 1")
        torch.set_num_threads(int(args.threads))
        command = "vlaad levers " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else ""
        results = measure_levers(
            args.run,
            args.out,
            levers,
            workers=args.workers,
            progress=not args.quiet,
            command=command,
            fresh_routes=args.fresh_routes,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad levers: error: {err}", file=sys.stderr)
        return 2
    if args.publish is not None:
        print(f"published: {publish_levers(results, args.publish)}")
    print(lever_table(results))
    return 0
