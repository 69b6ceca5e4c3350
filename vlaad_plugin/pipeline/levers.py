"""``vlaad levers``: the lever table of issue 15, measured on a finished run's routes.

Which change of the fine-tuning recipe lets a risk input pay off? Given a finished ``vlaad demo``
run directory, each *lever* fine-tunes its rows again from the run's pretrained checkpoint, with
the run's fine-tuning set (same states, order, seed and epochs unless the lever is the set
itself), and evaluates them on the run's evaluation routes and seeds (``results.json``'s)::

    vlaad levers --run runs/demo-quick --out runs/levers \\
        --levers lr100:oracle,lr10:oracle,lr100:mil,lr10:mil,logit:mil,set4x

The run directory is only read; everything goes to ``--out``: the lever checkpoints, the larger
fine-tuning sets, each cell's records, ``stages.json`` (a finished cell is not run again, writes
are atomic), ``levers.json`` (format `FORMAT`: config, seed, versions, every per-episode record,
the paired tests) and ``levers.md`` (the table, `lever_table`). ``--publish FILE`` writes the
records without per-tick traces (as ``vlaad report`` does) for ``docs/results``.

The levers (`ATOMS`; combine with ``+``, e.g. ``set4x+lr100``; the paper's recipe is none):

=========== ===========================================================================
``lr10``     the ``risk_*`` parameters learn at 10 x the fine-tuning lr (`BCConfig.risk_lr_scale`)
``lr100``    the same at 100 x
``logit``    the risk MLP reads the logit of the risk instead of ``2 p - 1``
             (`vlaad_plugin.adapters.tfpp.inject_risk`'s ``risk_input``; p clipped to
             [1e-4, 1 - 1e-4], so the oracle's many exact zeros all read -9.2)
``hist4``    the risk MLP reads the token's last 4 values, a frame (0.25 s) apart, oldest first,
             instead of the current one (`inject_risk`'s ``risk_history``; the fine-tuning rows
             from their episode's earlier rows, the closed loop from `windows.TickHistory`):
             the policy sees one frame per tick, so this gives it the risk's trend
``frames2``  the policy sees its last 2 frames, a frame (0.25 s) apart, instead of one: its own
             cue of motion (`TFPPConfig.frame_history`). It needs its own pretrained
             checkpoint, trained on the run's demonstrations with the run's recipe and seed; the
             lever's ``baseline`` (that checkpoint) and ``no_token`` rows come with it, and its
             rows compare with those. The fine-tuning set stays the run's (its DAgger states are
             the one-frame policy's)
``set4x``    a 4 x larger fine-tuning set: 4 x the expert and 4 x the DAgger episodes of the
             preset (the first quarter are the run's own episodes, same seeds); the no-token
             row is fine-tuned on it too, and the lever's rows compare with that one
``dagger8x`` 8 x the DAgger episodes (the pretrained policy drives, where it fails; the expert
             labels), the expert episodes unchanged: a set lever of near-collision states,
             combinable with ``set4x``
=========== ===========================================================================

A lever's rows (``:oracle+mil``; default `DEFAULT_ROWS`, with ``no_token`` added for a set lever)
are ``oracle`` (the diagnosis row's privileged risk, `vlaad_plugin.recipes.diagnosis`), ``mil``
(the run's VLAAD-MIL token), ``placebo`` (the VLAAD-MIL risk of other episodes, as the diagnosis
row: fine-tuned on the set's deranged MIL risk, driven with the run's ``finetune_vlaad_mil``
evaluation traces, deranged; it tells information from "one more input") and ``no_token`` (only
with a set lever: otherwise it is the run's own row, which no risk lever changes). Every cell is compared, route-paired (one-sided Wilcoxon and a
bootstrap ci95 over routes, `vlaad_plugin.closedloop.stats`), with the matching no-token row: the
run's ``finetune_no_token``, or the lever's own for a set lever.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from vlaad_plugin import recipes
from vlaad_plugin._io import atomic_write_json, atomic_write_text
from vlaad_plugin.closedloop.metrics import aggregate
from vlaad_plugin.closedloop.published import DROPPED_RECORD_KEYS
from vlaad_plugin.closedloop.rollout import RolloutConfig, evaluate
from vlaad_plugin.closedloop.routes import Route
from vlaad_plugin.closedloop.stats import route_means, wilcoxon_greater
from vlaad_plugin.executors import LocalExecutor
from vlaad_plugin.pipeline.presets import PipelinePreset
from vlaad_plugin.pipeline.report import versions
from vlaad_plugin.pipeline.rundir import RunDir
from vlaad_plugin.pipeline.stages import scorer_dirs
from vlaad_plugin.policies.tfpp import MAX_FRAME_HISTORY
from vlaad_plugin.recipes.base import RISK_INPUTS, StageContext
from vlaad_plugin.recipes.diagnosis import (
    PLACEBO_DONOR_ROW,
    SwappedTokenAgentFactory,
    write_placebo_traces,
)
from vlaad_plugin.strict import StrictConfig, check_choice, check_float, check_int
from vlaad_plugin.windows import MAX_RISK_HISTORY

__all__ = [
    "ATOMS",
    "DEFAULT_ROWS",
    "FORMAT",
    "LEVER_ROWS",
    "PAPER",
    "Lever",
    "add_arguments",
    "lever_table",
    "parse_levers",
    "publish_levers",
    "run",
    "measure_levers",
]

FORMAT = "vlaad-lever-results"
PAPER = "paper"
"""The reference rows' lever name: the run's own rows (the paper's recipe), not re-run."""
ATOMS: dict[str, dict[str, Any]] = {
    "lr10": {"risk_lr_scale": 10.0},
    "lr100": {"risk_lr_scale": 100.0},
    "logit": {"risk_input": "logit"},
    "hist4": {"risk_history": 4},
    "frames2": {"policy_frames": 2},
    "set4x": {"set_scale": 4},
    "dagger8x": {"dagger_scale": 8},
}
"""The named levers and the `Lever` fields each sets (see the module docstring)."""
LEVER_ROWS: dict[str, tuple[str, str | None]] = {
    "baseline": ("baseline", None),
    "no_token": ("finetune_no_token", None),
    "mil": ("finetune_vlaad_mil", "vlaad_mil"),
    "oracle": ("finetune_oracle", "oracle"),
    "placebo": ("finetune_placebo", "placebo"),
}
"""A lever row -> (the run's row of the same kind, the risk source it is fine-tuned with)."""
DEFAULT_ROWS = ("oracle", "mil")
# the run's rows the table shows beside the levers' (copied, never re-run)
_REFERENCE_ROWS = (
    "baseline",
    "finetune_no_token",
    "finetune_vlaad_mil",
    "finetune_oracle",
    "finetune_placebo",
)


def _own_set(fields: Mapping[str, Any]) -> bool:
    """Do a lever's fields (`ATOMS`' values) give it a fine-tuning set of its own?"""
    return fields.get("set_scale", 1) > 1 or fields.get("dagger_scale", 1) > 1


def _pretrains(fields: Mapping[str, Any]) -> bool:
    """Do a lever's fields give it a policy of its own to pretrain (more frames per tick)?"""
    return fields.get("policy_frames", 1) > 1


@dataclass(frozen=True)
class Lever(StrictConfig):
    """One named change of the fine-tuning recipe, and the rows it is measured on.

    Attributes:
        name: its spelling, atoms joined by ``+`` (``"lr100"``, ``"set4x+lr100"``).
        risk_lr_scale: the ``risk_*`` parameters' lr multiplier (1.0: the paper).
        risk_input: ``"probability"`` (the paper) or ``"logit"``.
        risk_history: token values the risk MLP reads, a frame apart (1: the paper).
        policy_frames: frames the policy sees per tick (1: the paper); more needs the lever's own
            pretrained checkpoint (its ``baseline`` row).
        set_scale: the fine-tuning set's expert and DAgger episodes times this (1: the run's).
        dagger_scale: its DAgger episodes times this, on top of ``set_scale`` (1: the run's).
        rows: `LEVER_ROWS` keys to fine-tune and evaluate.
    """

    name: str
    risk_lr_scale: float = 1.0
    risk_input: str = "probability"
    risk_history: int = 1
    policy_frames: int = 1
    set_scale: int = 1
    dagger_scale: int = 1
    rows: tuple[str, ...] = DEFAULT_ROWS

    def __post_init__(self) -> None:
        check_float(self, "risk_lr_scale", minimum=0.0, inclusive=False)
        check_choice(self, "risk_input", RISK_INPUTS)
        check_int(self, "risk_history", minimum=1, maximum=MAX_RISK_HISTORY)
        check_int(self, "policy_frames", minimum=1, maximum=MAX_FRAME_HISTORY)
        check_int(self, "set_scale", minimum=1)
        check_int(self, "dagger_scale", minimum=1)
        rows = tuple(self.rows)
        object.__setattr__(self, "rows", rows)
        unknown = [r for r in rows if r not in LEVER_ROWS]
        if unknown or not rows or len(set(rows)) != len(rows):
            raise ValueError(
                f"Lever.rows: expected distinct names of {list(LEVER_ROWS)}, got {list(rows)}"
            )
        if self.own_set and self.pretrains:
            raise ValueError(
                f"lever {self.name!r}: a frame lever pretrains on the run's demonstrations and "
                "fine-tunes on the run's set; it does not combine with a set lever"
            )
        own = {"no_token": self.own_set or self.pretrains, "baseline": self.pretrains}
        for row, needed in own.items():
            if not needed and row in rows:
                raise ValueError(
                    f"lever {self.name!r}: its {row} row would be the run's own "
                    f"{LEVER_ROWS[row][0]} (only a set lever, e.g. set4x, changes finetune_no_token and only a frame "
                    "lever, e.g. frames2, the baseline); leave it out"
                )
            if needed and row not in rows:
                raise ValueError(f"lever {self.name!r}: it needs its own {row} row (its control)")
        recipe = (self.risk_lr_scale, self.risk_input, self.risk_history, self.policy_frames)
        if not self.own_set and recipe == (1.0, "probability", 1, 1):
            raise ValueError(f"lever {self.name!r} changes nothing: it is the run's own recipe")

    @property
    def own_set(self) -> bool:
        """A set lever: it fine-tunes on a set of its own (and its own ``no_token`` row)."""
        return _own_set(vars(self))

    @property
    def pretrains(self) -> bool:
        """A frame lever: it pretrains its own checkpoint (its ``baseline`` row)."""
        return _pretrains(vars(self))

    @property
    def data_name(self) -> str:
        """The fine-tuning set it trains on: ``"run"``, ``"set<k>x"``, ``"dagger<k>x"`` or both
        joined by ``+``."""
        scales = (("set", self.set_scale), ("dagger", self.dagger_scale))
        return "+".join(f"{kind}{k}x" for kind, k in scales if k > 1) or "run"

    def cell(self, row: str) -> str:
        """A cell's name in the results: ``"<lever>/<the run's row name>"``."""
        return f"{self.name}/{LEVER_ROWS[row][0]}"

    def control(self) -> str:
        """The no-token row its cells are compared with."""
        if not self.own_set and not self.pretrains:
            return f"{PAPER}/finetune_no_token"
        return self.cell("no_token")


def parse_levers(spec: str | Sequence[str]) -> list[Lever]:
    """``"lr100:oracle,logit:mil,set4x"`` (or its items) -> levers, in the order given.

    Each item is ``ATOM[+ATOM...][:ROW[+ROW...]]`` (`ATOMS`, `LEVER_ROWS`); without rows a lever
    gets `DEFAULT_ROWS`; a set lever always gets ``no_token`` (first), a frame lever ``baseline``
    and ``no_token``. Unknown names, one field set twice and repeated cells are errors that list
    the valid spellings.
    """
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    items = [s for s in items if s]
    if not items:
        raise ValueError(f"--levers: expected at least one of {list(ATOMS)}, got none")
    levers: dict[str, Lever] = {}
    asked: dict[str, tuple[str, ...]] = {}
    for item in items:
        name, _, row_part = item.partition(":")
        fields: dict[str, Any] = {}
        for atom in name.split("+"):
            if atom not in ATOMS:
                raise ValueError(
                    f"lever {item!r}: unknown {atom!r}; expected {list(ATOMS)} joined by '+', "
                    f"then optionally ':' and rows of {list(LEVER_ROWS)} joined by '+'"
                )
            clash = set(fields) & set(ATOMS[atom])
            if clash:
                raise ValueError(f"lever {item!r}: {atom!r} sets {sorted(clash)} a second time")
            fields.update(ATOMS[atom])
        rows = tuple(r.strip() for r in row_part.split("+")) if row_part else DEFAULT_ROWS
        if name in asked:  # lr100:oracle,lr100:mil -> one lever, both rows
            repeated = set(asked[name]) & set(rows)
            if repeated:
                raise ValueError(f"lever {name!r}: rows {sorted(repeated)} asked twice")
        asked[name] = (*asked.get(name, ()), *rows)
        rows = asked[name]
        frames = _pretrains(fields)
        if (_own_set(fields) or frames) and "no_token" not in rows:
            rows = ("no_token", *rows)  # its control: fine-tuned on its own set / checkpoint
        if frames and "baseline" not in rows:
            rows = ("baseline", *rows)  # a frame lever's own pretrained checkpoint
        levers[name] = Lever(name=name, rows=rows, **fields)
    return list(levers.values())


def _merged(previous: Sequence[Lever], levers: Sequence[Lever]) -> list[Lever]:
    """The levers an output directory holds: the earlier calls' (first, so their cells keep their
    place) with this call's rows added; a name spelled again must mean the same lever."""
    out = {lv.name: lv for lv in previous}
    for lv in levers:
        old = out.get(lv.name)
        if old is None:
            out[lv.name] = lv
            continue
        if old.replace(rows=lv.rows) != lv:
            raise ValueError(
                f"lever {lv.name!r}: recorded as {old.to_dict()}, asked as {lv.to_dict()}"
            )
        out[lv.name] = old.replace(rows=(*old.rows, *(r for r in lv.rows if r not in old.rows)))
    return list(out.values())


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


def _factory(run: _Run, ctx: StageContext, row: str) -> Any:
    run_row, source = LEVER_ROWS[row]
    policy = str(Path(ctx.policy_dirs[run_row]).resolve())
    if source is None:
        return run.recipe.agent_factory(policy, None)
    mil = str(Path(ctx.scorer_dirs["vlaad_mil"]).resolve())
    inner = run.recipe.agent_factory(policy, mil)
    if source == "vlaad_mil":
        return inner
    traces = None
    if source == "placebo":  # the run's VLAAD-MIL traces, deranged (as its placebo row)
        traces = str(Path(ctx.root) / "eval" / "placebo_traces.json")
        write_placebo_traces(run.records(PLACEBO_DONOR_ROW), traces, ctx.seed)
    return SwappedTokenAgentFactory(inner, source, traces)


def _file_name(cell: str) -> str:
    return cell.replace("/", "__").replace("+", "_") + ".json"


def _run_cell(
    run: _Run, out: RunDir, lever: Lever, row: str, ev: dict, pool, progress, log
) -> None:
    """Fine-tune and evaluate one cell (each a cached stage of ``out``)."""
    ctx = _context(run, out, lever, pool, progress, log)
    if lever.own_set:
        out.stage(f"data {lever.data_name}", lambda: run.recipe.finetune_data(ctx))
    if lever.pretrains:  # the run's demonstrations, recipe and seed; its own policy config
        pretrain_ctx = replace(ctx, data_dir=run.root / f"policy_data{run.recipe.dir_suffix}")
        out.stage(f"pretrain {lever.name}", lambda: run.recipe.pretrain(pretrain_ctx))
    run_row, source = LEVER_ROWS[row]
    cell = lever.cell(row)
    if row != "baseline":
        out.stage(f"finetune {cell}", lambda: run.recipe.finetune_rows(ctx, [(run_row, source)]))
    path = out.root / "eval" / _file_name(cell)

    def evaluate_cell() -> dict[str, Any]:
        records = evaluate(
            {cell: _factory(run, ctx, row)},
            ev["routes"],
            ev["seeds"],
            ev["rollout"],
            executor=pool,
            progress=progress,
        )[cell]
        atomic_write_json(path, records)
        return {"episodes": len(records), "records": str(path.relative_to(out.root))}

    out.stage(f"evaluate {cell}", evaluate_cell)


def _compare(rows: Mapping[str, Sequence[Mapping[str, Any]]], a: str, b: str) -> dict[str, Any]:
    """Route-paired ``a > b`` on DS (routes both rows have)."""
    ma, mb = route_means(rows[a]), route_means(rows[b])
    shared = sorted(set(ma) & set(mb))
    if not shared:
        raise ValueError(f"rows {a!r} and {b!r} share no route")
    res = wilcoxon_greater([ma[r] for r in shared], [mb[r] for r in shared])
    return {"a": a, "b": b, "alternative": f"{a} > {b}", **res}


def _comparisons(rows: Mapping[str, Any], cells: Mapping[str, Mapping[str, Any]]) -> list[dict]:
    out = []
    for cell, meta in cells.items():
        if meta["control"] != cell:  # (a set lever's no-token row is its own control)
            out.append({**_compare(rows, cell, meta["control"]), "kind": "vs no-token"})
        if meta["paper_row"] != cell and meta["paper_row"] in rows:
            out.append({**_compare(rows, cell, meta["paper_row"]), "kind": "vs paper recipe"})
        placebo = f"{meta['lever']}/finetune_placebo"
        if meta["row"] == "mil" and placebo in cells:  # information, not one more input
            out.append({**_compare(rows, cell, placebo), "kind": "vs placebo, same lever"})
    return out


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


def _build(run: _Run, levers: Sequence[Lever], rows, cells, out: RunDir, command: str) -> dict:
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
        "comparisons": _comparisons(rows, cells),
        "routes": run.results["routes"],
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


def _open_out(run: _Run, out_dir: str | os.PathLike, levers: Sequence[Lever], log) -> tuple:
    """The output run directory, and every lever it holds (earlier calls' merged with these)."""
    out_root = Path(out_dir).resolve()
    if out_root == run.root.resolve():
        raise ValueError("--out must not be the --run directory (the run's rows stay untouched)")
    state_path = out_root / "stages.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    if state.get("_run", str(run.root.resolve())) != str(run.root.resolve()):
        raise ValueError(f"--out {out_root} holds levers of another run ({state['_run']})")
    held = _merged([Lever.from_dict(d) for d in state.get("_levers", [])], levers)
    names = [
        f"{kind} {lv.cell(r)}"
        for lv, r in _cells(held)
        for kind in ("finetune", "evaluate")
        if (kind, r) != ("finetune", "baseline")  # a checkpoint of its own: pretrained
    ]
    data = sorted({f"data {lv.data_name}" for lv in held if lv.own_set})
    pretrained = [f"pretrain {lv.name}" for lv in held if lv.pretrains]
    out = RunDir(out_root, run.preset, [*data, *pretrained, *names], None, log)
    out.state.update(_run=str(run.root.resolve()), _levers=[lv.to_dict() for lv in held])
    out.save()
    return out, held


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
        "data": out.info(f"data {lever.data_name}") if lever.own_set else "run",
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
) -> dict[str, Any]:
    """Fine-tune and evaluate the cells of ``levers`` into ``out_dir``, in order (cells finished
    there before are not run again); returns the results object of every finished cell there
    (also written to ``out_dir / "levers.json"`` and, as `lever_table`, ``levers.md``)."""
    run = _Run.load(run_dir)
    out, held = _open_out(run, out_dir, levers, log)
    pool = executor if executor is not None else LocalExecutor(int(workers))
    ev = {
        "routes": [Route.from_dict(r) for r in run.results["routes"]],
        "seeds": list(run.results["seeds"]),
        "rollout": RolloutConfig.from_dict(run.results["config"]["rollout"]),
    }
    for lever, row in _cells(levers):
        _run_cell(run, out, lever, row, ev, pool, progress, log)
    rows = {f"{PAPER}/{r}": run.records(r) for r in _REFERENCE_ROWS if r in run.results["rows"]}
    cells: dict[str, dict[str, Any]] = {}
    for lever, row in _cells(held):  # this call's and the earlier calls' finished cells
        cell = lever.cell(row)
        if out.done(f"evaluate {cell}"):
            rows[cell] = json.loads((out.root / "eval" / _file_name(cell)).read_text())
            cells[cell] = _cell_meta(out, lever, row)
    results = _build(run, held, rows, cells, out, command)
    atomic_write_json(out.root / "levers.json", results)
    atomic_write_text(out.root / "levers.md", lever_table(results) + "\n")
    return results


def publish_levers(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write ``results`` without the bulky per-episode keys (`DROPPED_RECORD_KEYS`) and with the
    per-epoch histories kept, compact, to ``path``."""
    if results.get("format") != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {results.get('format')!r}")
    data = dict(results)
    data["rows"] = {
        name: [{k: v for k, v in rec.items() if k not in DROPPED_RECORD_KEYS} for rec in recs]
        for name, recs in results["rows"].items()
    }
    path = Path(path)
    atomic_write_json(path, data, separators=(",", ":"), allow_nan=False)
    return path


def _fmt_p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _movement(meta: Mapping[str, Any]) -> str:
    m = meta.get("finetune", {}).get("risk_movement")
    if not m:
        return "—"
    return f"{m['max_abs']:.3g} / {m['spread']:.3g}"


def lever_table(results: Mapping[str, Any]) -> str:
    """The lever table, recomputed from the per-episode records of ``results`` alone: DS,
    Col/km, ΔDS vs the matching no-token row [ci95] and its one-sided Wilcoxon p, the same vs the
    paper recipe's row of that kind, and the risk weights' movement."""
    rows, cells = results["rows"], results["cells"]
    lines = [
        "| lever | row | DS | Col/km | ΔDS vs w/o [95 % CI] | p (> w/o) | ΔDS vs paper row (p) "
        "| steps | risk max Δw / spread |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    reference = results.get("reference", {})
    for name in (n for n in rows if n.startswith(f"{PAPER}/")):
        s = aggregate(rows[name])
        lines.append(
            f"| {PAPER} | {name.split('/', 1)[1]} | {s['ds']:.2f} | {s['col_per_km']:.3f} "
            f"| (the run's row) | | | | {_movement(reference.get(name, {}))} |"
        )
    for cell, meta in cells.items():
        s = aggregate(rows[cell])
        vs = "(its own checkpoint)" if meta["row"] == "baseline" else "(its own control)"
        p = ""
        if meta["control"] != cell:
            t = _compare(rows, cell, meta["control"])
            vs = f"{t['mean_diff']:+.2f} [{t['ci95'][0]:+.2f}, {t['ci95'][1]:+.2f}]"
            p = _fmt_p(t["p"])
        paper = ""
        if meta["paper_row"] != cell and meta["paper_row"] in rows:
            t = _compare(rows, cell, meta["paper_row"])
            paper = f"{t['mean_diff']:+.2f} ({_fmt_p(t['p'])})"
        steps = meta.get("finetune", {}).get("steps", "")
        lines.append(
            f"| {meta['lever']} | {meta['row']} | {s['ds']:.2f} | {s['col_per_km']:.3f} | {vs} "
            f"| {p} | {paper} | {steps} | {_movement(meta)} |"
        )
    n = len(results["routes"]) * len(results["seeds"])
    lines.append("")
    pipeline = results.get("pipeline_seeds")  # a pooled table (`lever_seeds.pool`)
    if pipeline:
        lines.append(
            f"Pipeline seeds {', '.join(map(str, pipeline))} pooled: {len(results['routes'])} "
            f"(pipeline seed, route) pairs x {len(results['seeds'])} seeds = {n} episodes per "
            "row; tests are paired per (pipeline seed, route) (mean DS over seeds), one-sided "
            "Wilcoxon, bootstrap ci95 over the pairs; steps and risk movement: the per-seed files."
        )
        return "\n".join(lines)
    lines.append(
        f"{len(results['routes'])} routes x {len(results['seeds'])} seeds = {n} episodes per row; "
        "tests are route-paired (mean DS over seeds), one-sided Wilcoxon, bootstrap ci95 over "
        "routes. risk max Δw: the largest absolute change of any risk parameter; spread: "
        "the norm of Δ(1) - Δ(0), how far apart the token puts risk 0 and 1."
    )
    return "\n".join(lines)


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
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"vlaad levers: error: {err}", file=sys.stderr)
        return 2
    if args.publish is not None:
        print(f"published: {publish_levers(results, args.publish)}")
    print(lever_table(results))
    return 0
