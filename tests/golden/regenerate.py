"""Regenerate the golden smoke results (`tests/golden/smoke-<policy>.json`).

    ./run python tests/golden/regenerate.py

Runs the smoke pipeline for the TF++ stack, then the SB3 and LeRobot stacks on copies of its run
directory (`--redo demos`, as `tests/test_demo.py` does), and keeps every per-episode record of
`results.json` except wall-clock timings. `tests/test_demo.py` compares the same runs against these
files: a change that is meant to alter the smoke results regenerates them in the same commit and
says why.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

from vlaad_plugin.pipeline import PRESETS, run_pipeline

HERE = Path(__file__).resolve().parent
POLICIES = ("tfpp", "sb3", "lerobot")
# Wall-clock measurements in an episode record: they differ on every run.
VOLATILE_KEYS = frozenset({"timing_ms", "seconds", "wall_s", "per_tick_ms"})


# Floats agree to this relative tolerance across machines: the same code and seeds gave driving
# scores up to 1.4e-5 apart (relative; a LeRobot fine-tune, 1.3e-7 for TF++) on two CPU models,
# whose BLAS kernels differ; structure, outcomes, ticks and infractions must still match exactly.
FLOAT_REL_TOL = 1e-3


def mismatch(got, golden, where: str = "") -> str | None:
    """Where ``got`` first differs from ``golden`` (None: equal): structure, strings, ints and
    bools exactly, floats within `FLOAT_REL_TOL` (relative) or 1e-9 (absolute)."""
    if isinstance(golden, float) and isinstance(got, (int, float)) and not isinstance(got, bool):
        if math.isclose(got, golden, rel_tol=FLOAT_REL_TOL, abs_tol=1e-9):
            return None
        return f"{where}: {got!r} != {golden!r}"
    if isinstance(golden, dict) and isinstance(got, dict):
        if got.keys() != golden.keys():
            return f"{where}: keys {sorted(got)} != {sorted(golden)}"
        for k in golden:
            found = mismatch(got[k], golden[k], f"{where}.{k}")
            if found:
                return found
        return None
    if isinstance(golden, list) and isinstance(got, list):
        if len(got) != len(golden):
            return f"{where}: {len(got)} items != {len(golden)}"
        for i, (a, b) in enumerate(zip(got, golden, strict=True)):
            found = mismatch(a, b, f"{where}[{i}]")
            if found:
                return found
        return None
    return (
        None if got == golden and type(got) is type(golden) else f"{where}: {got!r} != {golden!r}"
    )


def golden_rows(results: dict) -> dict[str, list[dict]]:
    """Every row's per-episode records without wall-clock timings."""

    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k not in VOLATILE_KEYS}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value

    return {row: strip(records) for row, records in results["rows"].items()}


def run_smoke(policy: str, tfpp_run: Path, out: Path) -> dict:
    """The smoke results of one stack; SB3 and LeRobot reuse the TF++ run's data and scorers."""
    if policy == "tfpp":
        run_pipeline(PRESETS["smoke"], out, progress=False, log=[].append)
    else:
        shutil.copytree(tfpp_run, out)
        run_pipeline(
            PRESETS["smoke"], out, progress=False, log=[].append, redo="demos", policy=policy
        )
    return json.loads((out / "results.json").read_text())


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        tfpp_run = Path(tmp) / "tfpp"
        for policy in POLICIES:
            out = tfpp_run if policy == "tfpp" else Path(tmp) / policy
            rows = golden_rows(run_smoke(policy, tfpp_run, out))
            path = HERE / f"smoke-{policy}.json"
            path.write_text(json.dumps({"policy": policy, "rows": rows}, indent=1, sort_keys=True))
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
