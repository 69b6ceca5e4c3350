"""A shield switched on per road type, composed exactly from episodes already driven.

A probe drives the baseline and each shield row on the same routes and episode seeds, and each
episode is its own simulation (seeded, deterministic, nothing carried between episodes). A
shield that is on only on some roads ("on motorways, not in roundabouts") therefore drives,
episode for episode, the shield row's episodes on those roads and the baseline's (the same
policy, nothing overridden) on the others. `gate` builds that row from the two; no episode is
driven again, and none is changed.

What the gate may know (``by``, `GATE_KEYS`): ``"road"``, the scenario's road type
(`vlaad_plugin.sim.scenarios.ScenarioSpec.road_type`: motorway, motorway on-ramp, intersection,
roundabout), which a car's map gives it; or ``"scenario"``, which also tells a motorway with a
stalled car ahead (``highway-blocked``) from one without (``highway``): privileged, since no map
knows the blockage before the car sees it. It is there to bound what the road type misses.

Which roads to gate on is a choice, so it is made on one set of probes and tested on another
(`choose_gate`): over every subset of the roads, the one with the fewest collisions per km whose
share of overridden ticks fits a budget; ties go to fewer overrides.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from vlaad_plugin.closedloop.metrics import aggregate, scenario_of
from vlaad_plugin.closedloop.shield_metrics import shield_episode
from vlaad_plugin.sim.scenarios import get_scenario

__all__ = ["GATE_KEYS", "choose_gate", "gate", "gate_label", "overridden_share", "road_of"]

Record = Mapping[str, Any]


def road_of(record: Record) -> str:
    """The road type of an episode's scenario (``"motorway"`` for ``"highway-blocked/v3"``)."""
    return get_scenario(scenario_of(record)).road_type


GATE_KEYS: dict[str, Callable[[Record], str]] = {"road": road_of, "scenario": scenario_of}
"""What a gate may switch on (see the module docstring): the road type, or the scenario."""


def _key(by: str) -> Callable[[Record], str]:
    if by not in GATE_KEYS:
        raise ValueError(f"gate: by must be one of {sorted(GATE_KEYS)}, got {by!r}")
    return GATE_KEYS[by]


def gate(
    shielded: Sequence[Record],
    baseline: Sequence[Record],
    on: Sequence[str],
    by: str = "road",
) -> list[dict[str, Any]]:
    """The records of ``shielded``'s shield switched on only where ``by`` (`GATE_KEYS`) is in
    ``on``: its own episode there, elsewhere the baseline's twin (same route and seed) with an
    empty shield log."""
    key = _key(by)
    known = {key(r) for r in shielded}
    on = set(on)
    if not on <= known:
        raise ValueError(f"gate: no episodes on {sorted(on - known)} (by {by}: {sorted(known)})")
    twins = {(r["route"], r["seed"]): r for r in baseline}
    out = []
    for rec in shielded:
        if key(rec) in on:
            out.append(dict(rec))
            continue
        twin = twins.get((rec["route"], rec["seed"]))
        if twin is None:
            raise ValueError(f"gate: no baseline episode for {rec['route']} seed {rec['seed']}")
        idle = {"ticks": int(twin["ticks"]), "interventions": 0, "engagements": 0, "intervals": []}
        out.append({**twin, "shield": idle})
    return out


def overridden_share(records: Sequence[Record]) -> float:
    """Overridden ticks / driven ticks over the records' shield logs."""
    logs = [shield_episode(r) for r in records]
    if None in logs:
        raise ValueError("overridden_share: a record has no shield log")
    ticks = sum(int(log["ticks"]) for log in logs)
    return sum(int(log["interventions"]) for log in logs) / ticks if ticks else 0.0


def choose_gate(
    shielded: Sequence[Record], baseline: Sequence[Record], budget: float, by: str = "road"
) -> dict[str, Any]:
    """Where to gate ``shielded``'s shield on (`gate`), chosen on these records: of every subset
    of the roads (``by``), the lowest Col/km with an overridden share <= ``budget`` (ties: fewer
    overrides).

    Returns ``on`` (sorted), its ``col_per_km`` and ``overridden``, ``by``, ``budget``, and
    ``candidates``: every subset's figures, in the order tried (the empty one is the baseline).
    """
    if not 0.0 <= budget <= 1.0:
        raise ValueError(f"choose_gate: budget must be in [0, 1], got {budget}")
    key = _key(by)
    places = sorted({key(r) for r in shielded})
    candidates = []
    for k in range(len(places) + 1):
        for subset in itertools.combinations(places, k):
            records = gate(shielded, baseline, subset, by)
            candidates.append({
                "on": list(subset),
                "col_per_km": aggregate(records)["col_per_km"],
                "overridden": overridden_share(records),
            })  # fmt: skip
    fits = [c for c in candidates if c["overridden"] <= budget]  # the empty subset always fits
    best = min(fits, key=lambda c: (c["col_per_km"], c["overridden"]))
    return {**best, "by": by, "budget": budget, "candidates": candidates}


def gate_label(row: str, on: Sequence[str]) -> str:
    """``ROW[a+b]``: the name of ``row`` gated on ``a`` and ``b``."""
    return f"{row}[{'+'.join(sorted(on))}]"
