"""The run directory of a pipeline run: stage bookkeeping (``stages.json``) and caching."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.pipeline.presets import DIAGNOSIS_FIELDS, EVALUATION_FIELDS, PipelinePreset

__all__ = ["RunDir"]


class RunDir:
    """A run directory: which stages finished (with their info and timings) and for which preset.

    Args:
        root: the directory (created).
        preset: the run's preset; a directory of another preset is refused unless only
            `EVALUATION_FIELDS` differ (then evaluate and every later stage run again) or
            `DIAGNOSIS_FIELDS` (then the diagnosis stage and the report; `_forget_after`).
        stages: the pipeline's stage names, in order.
        redo: re-run this stage and every later one.
        log: where stage lines go.
    """

    def __init__(
        self,
        root: Path,
        preset: PipelinePreset,
        stages: Sequence[str],
        redo: str | None,
        log: Callable[[str], None],
    ) -> None:
        self.root = root
        self.stages = tuple(stages)
        self.log = log
        root.mkdir(parents=True, exist_ok=True)
        self.state_path = root / "stages.json"
        self.state = json.loads(self.state_path.read_text()) if self.state_path.is_file() else {}
        previous = self.state.get("_preset")
        current = json.loads(json.dumps(preset.to_dict()))  # tuples -> lists, as stored
        if previous is not None and previous != current:
            # A field the stored preset lacks (added since) counts as its default.
            defaults = _field_defaults(type(preset))
            changed = sorted(
                k
                for k in set(previous) | set(current)
                if previous.get(k, defaults.get(k)) != current.get(k, defaults.get(k))
            )
            if set(changed) - set(EVALUATION_FIELDS) - set(DIAGNOSIS_FIELDS):
                raise ValueError(
                    f"{root} holds a run of another preset configuration "
                    f"({previous.get('name')!r}; fields {changed} differ); use another --out or "
                    "delete it"
                )
            if changed:  # (none: only fields added since, at their defaults)
                self._forget_after(changed)
        self.state["_preset"] = current
        if redo is not None:
            for s in self.stages[self.stages.index(redo) :]:
                self.state.pop(s, None)
        self.save()

    def _forget_after(self, changed: list[str]) -> None:
        """Evaluation fields changed: evaluate and every later stage run again; only diagnosis
        fields: the diagnosis stage and the report. A stage list without those stages (`vlaad
        levers`' cells, each ``"evaluate <cell>"``) forgets every evaluation on an evaluation
        change, and nothing on a diagnosis one: its cells do not read the diagnosis settings."""
        evaluation = bool(set(changed) & set(EVALUATION_FIELDS))
        first = "evaluate" if evaluation else "diagnosis"
        if first in self.stages:
            forget = list(self.stages[self.stages.index(first) :])
            what = f"{first} and later stages"
        else:
            forget = [s for s in self.stages if evaluation and s.startswith("evaluate ")]
            what = "every evaluation" if forget else "nothing (no stage reads them)"
        self.log(f"evaluation settings changed ({changed}): re-running {what}")
        for s in forget:
            self.state.pop(s, None)

    def save(self) -> None:
        """Write ``stages.json`` atomically."""
        atomic_write_json(self.state_path, self.state, indent=2)

    def claim_policy(self, policy: str, default: str, first_policy_stage: str) -> None:
        """Record the policy stack of the policy stages; refuse a directory whose policy stages
        (from ``first_policy_stage`` on) were run by another one."""
        if policy == default and "_policy" not in self.state:
            return
        previous = self.state.get("_policy", default)
        later = self.stages[self.stages.index(first_policy_stage) :]
        if previous != policy and any(self.done(s) for s in later):
            raise ValueError(
                f"{self.root} holds policy stages of --policy {previous}; use another --out, or "
                f"--redo {first_policy_stage} to redo the policy stages with --policy {policy}"
            )
        self.state["_policy"] = policy
        self.save()

    def done(self, stage: str) -> bool:
        """Whether ``stage`` finished."""
        return stage in self.state

    def info(self, stage: str) -> dict[str, Any]:
        """A finished stage's info."""
        return self.state[stage].get("info", {})

    def stage(self, stage: str, fn: Callable[[], Any]) -> dict[str, Any]:
        """Run ``fn`` as ``stage`` unless it finished before; returns the stage's info."""
        if self.done(stage):
            self.log(f"[{stage}] cached ({self.state[stage]['seconds']:.1f} s when run)")
            return self.info(stage)
        self.log(f"[{stage}] running")
        t0, c0 = time.perf_counter(), time.process_time()
        info = fn() or {}
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        self.state[stage] = {"seconds": seconds, "main_process_cpu_seconds": cpu, "info": info}
        self.save()
        self.log(f"[{stage}] done in {seconds:.1f} s (main-process CPU {cpu:.1f} s)")
        return info

    def seconds(self) -> dict[str, float]:
        """Wall-clock seconds of each finished stage, in stage order."""
        return {s: float(self.state[s]["seconds"]) for s in self.stages if s in self.state}


def _field_defaults(cls: type) -> dict[str, Any]:
    """``{field: default}`` of a preset class, as stored (JSON types)."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = json.loads(json.dumps(f.default))
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = json.loads(json.dumps(f.default_factory()))
    return out
