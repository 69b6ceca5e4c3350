"""CARLA-Leaderboard-style closed-loop metrics: RC, IS, DS, km and collisions per km.

The paper's appendix ("CARLA Leaderboard Scoring System") defines, per route *i*:

- **route completion** ``R_i``: the percentage (0-100) of the route's length driven, measured
  along the planned route (`vlaad_plugin.closedloop.progress`: the ego's projection onto the
  planned roads, so weaving, driving back and forth or taking another exit earn nothing). A
  collision ends the route (our env terminates on it); getting stuck ends it too ("agent
  blocked"), and so does leaving the planned route (CARLA's route deviation).
- **infraction penalty** ``P_i``. Two forms exist:

  * Leaderboard **2.1** (the paper's main metric, :func:`infraction_penalty`):
    ``P_i = 1 / (1 + sum_j c_j * n_j)`` with severity coefficients ``c_j``
    (`PENALTY_COEFFICIENTS`: 1.0 pedestrian, 0.70 vehicle, 0.60 layout/static collisions). It
    starts at 1 and falls *hyperbolically*: each extra infraction costs less than the previous
    one, and the penalty never reaches 0.
  * The **multiplicative** form of Leaderboard 1.0 / 2.0 (:func:`infraction_penalty_product`):
    ``P_i = prod_j p_j ** n_j`` with per-type factors ``p_j`` in (0, 1] (`PRODUCT_PENALTIES`: the
    LB 1.0 table, 0.50 pedestrian, 0.60 vehicle, 0.65 static). It falls *geometrically* with
    every infraction, which (together with frequent infractions) rewarded stopping early; LB 2.1
    replaced it for that reason. For a single infraction both forms are comparable
    (vehicle: 1 / 1.7 = 0.588 vs 0.60); for many they diverge (three vehicle collisions:
    1 / 3.1 = 0.323 vs 0.6 ** 3 = 0.216).

- **driving score** ``DS_i = R_i * P_i`` (0-100), reported with the LB 2.1 penalty.

Our infraction types (from ``vlaad_plugin.sim``'s infraction log, plus the rollout's own):
``pedestrian``, ``vehicle``, ``layout`` (static objects: stalled cars, ramp barrier),
``offroad`` (the ego left the road and hit the roadside: a static-layout collision, so it gets
the layout coefficient 0.60 / factor 0.65) and ``stuck`` (the ego stood still too long; as
CARLA's "agent blocked" it ends the route, which RC already charges, so its coefficient is 0 /
factor 1). Unknown types are an error, never silently free.

Table aggregates (the paper's Table 4 columns): ``km`` is the total distance over all routes,
averaged over seeds; ``Col/km`` is collisions (every type in `COLLISION_TYPES`) per km driven;
``RC``, ``IS`` and ``DS`` are means over every (route, seed) episode.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

__all__ = [
    "PENALTY_COEFFICIENTS",
    "PRODUCT_PENALTIES",
    "COLLISION_TYPES",
    "INFRACTION_TYPES",
    "infraction_counts",
    "infraction_penalty",
    "infraction_penalty_product",
    "route_completion",
    "driving_score",
    "episode_record",
    "aggregate",
    "scenario_of",
]

# Leaderboard 2.1 severity coefficients c_j in P = 1 / (1 + sum c_j n_j).
PENALTY_COEFFICIENTS: Mapping[str, float] = MappingProxyType(
    {"pedestrian": 1.0, "vehicle": 0.70, "layout": 0.60, "offroad": 0.60, "stuck": 0.0}
)
# Leaderboard 1.0 / 2.0 multiplicative factors p_j in P = prod p_j ** n_j.
PRODUCT_PENALTIES: Mapping[str, float] = MappingProxyType(
    {"pedestrian": 0.50, "vehicle": 0.60, "layout": 0.65, "offroad": 0.65, "stuck": 1.0}
)
COLLISION_TYPES = ("pedestrian", "vehicle", "layout", "offroad")
INFRACTION_TYPES = (*COLLISION_TYPES, "stuck")


def infraction_counts(
    infractions: Iterable[Mapping[str, Any]] | Mapping[str, int],
) -> dict[str, int]:
    """Count infractions per type.

    Args:
        infractions: a list of infraction dicts (each with a ``type``), or a ``{type: count}``
            mapping (returned validated).

    Returns:
        ``{type: n}`` for the types that occurred.
    """
    if isinstance(infractions, Mapping):
        counts = {}
        for kind, n in infractions.items():
            if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
                raise ValueError(f"infraction count for {kind!r}: expected an int >= 0, got {n!r}")
            counts[str(kind)] = int(n)
    else:
        counts = Counter()
        for i, inf in enumerate(infractions):
            if not isinstance(inf, Mapping) or "type" not in inf:
                raise ValueError(f"infraction {i}: expected a dict with a 'type' key, got {inf!r}")
            counts[str(inf["type"])] += 1
        counts = dict(counts)
    unknown = sorted(set(counts) - set(INFRACTION_TYPES))
    if unknown:
        raise ValueError(
            f"unknown infraction type(s) {unknown}; expected one of {list(INFRACTION_TYPES)} "
            "(add a documented coefficient before logging a new type)"
        )
    return {k: v for k, v in counts.items() if v}


def _table(table: Mapping[str, float] | None, default: Mapping[str, float]) -> Mapping[str, float]:
    return default if table is None else {**default, **table}


def infraction_penalty(
    infractions: Iterable[Mapping[str, Any]] | Mapping[str, int],
    coefficients: Mapping[str, float] | None = None,
) -> float:
    """Leaderboard 2.1 infraction penalty ``1 / (1 + sum_j c_j n_j)`` in (0, 1].

    Args:
        infractions: infraction dicts (with ``type``) or ``{type: count}``.
        coefficients: overrides of `PENALTY_COEFFICIENTS` (``c_j >= 0``).
    """
    table = _table(coefficients, PENALTY_COEFFICIENTS)
    total = 0.0
    for kind, n in infraction_counts(infractions).items():
        c = float(table[kind])
        if not (math.isfinite(c) and c >= 0):
            raise ValueError(f"coefficient for {kind!r}: expected a finite number >= 0, got {c}")
        total += c * n
    return 1.0 / (1.0 + total)


def infraction_penalty_product(
    infractions: Iterable[Mapping[str, Any]] | Mapping[str, int],
    penalties: Mapping[str, float] | None = None,
) -> float:
    """Multiplicative (Leaderboard 1.0 / 2.0) infraction penalty ``prod_j p_j ** n_j`` in [0, 1].

    Args:
        infractions: infraction dicts (with ``type``) or ``{type: count}``.
        penalties: overrides of `PRODUCT_PENALTIES` (``p_j`` in (0, 1]).
    """
    table = _table(penalties, PRODUCT_PENALTIES)
    out = 1.0
    for kind, n in infraction_counts(infractions).items():
        p = float(table[kind])
        if not 0.0 < p <= 1.0:
            raise ValueError(f"penalty factor for {kind!r}: expected a number in (0, 1], got {p}")
        out *= p**n
    return out


def route_completion(distance_m: float, route_length_m: float, *, completed: bool = False) -> float:
    """Percentage (0-100) of the route driven: ``100 * min(1, distance / length)``.

    Args:
        distance_m: metres of progress along the planned route.
        route_length_m: the route's length (> 0).
        completed: the route ended by reaching its goal (the planned exit, the goal point): 100.
    """
    if not (math.isfinite(route_length_m) and route_length_m > 0):
        raise ValueError(f"route_length_m: expected a finite number > 0, got {route_length_m!r}")
    if not (math.isfinite(distance_m) and distance_m >= 0):
        raise ValueError(f"distance_m: expected a finite number >= 0, got {distance_m!r}")
    if completed:
        return 100.0
    return 100.0 * min(1.0, distance_m / route_length_m)


def driving_score(route_completion_pct: float, penalty: float) -> float:
    """``DS = RC * IS``: RC in 0-100, IS in [0, 1] -> DS in 0-100."""
    if not 0.0 <= route_completion_pct <= 100.0:
        raise ValueError(
            f"route_completion_pct: expected a percentage in [0, 100], got {route_completion_pct}"
            " (a fraction in [0, 1]? multiply by 100)"
        )
    if not 0.0 <= penalty <= 1.0:
        raise ValueError(f"penalty: expected a number in [0, 1], got {penalty}")
    return route_completion_pct * penalty


def episode_record(
    *,
    route: str,
    seed: int,
    distance_m: float,
    route_length_m: float,
    infractions: list[dict[str, Any]],
    completed: bool = False,
    progress_m: float | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """One results.json record: route, seed, km (``distance_m`` driven), route_completion
    (0-100, from ``progress_m`` along the planned route; None: the distance driven is the
    progress, as on a straight road), infractions, infraction_penalty (LB 2.1),
    infraction_penalty_product (LB 1.0/2.0), driving_score, plus ``extra`` keys (outcome, ticks,
    timings, ...)."""
    progress = float(distance_m if progress_m is None else progress_m)
    rc = route_completion(progress, route_length_m, completed=completed)
    penalty = infraction_penalty(infractions)
    return {
        "route": str(route),
        "seed": int(seed),
        "km": float(distance_m) / 1000.0,
        "route_length_m": float(route_length_m),
        "progress_m": progress,
        "route_completion": rc,
        "infractions": [dict(i) for i in infractions],
        "infraction_penalty": penalty,
        "infraction_penalty_product": infraction_penalty_product(infractions),
        "driving_score": driving_score(rc, penalty),
        **extra,
    }


def scenario_of(record: Mapping[str, Any]) -> str:
    """``"merge"`` of an episode on ``"merge/v3@9000001"`` (its record's scenario, else route)."""
    return str(record.get("scenario") or record["route"].split("@")[0]).split("/")[0]


def aggregate(records: list[Mapping[str, Any]]) -> dict[str, Any]:
    """The table row of one configuration (see the module docstring for each column).

    Returns:
        ``km``, ``col_per_km``, ``rc``, ``is``, ``is_product``, ``ds`` (+ ``ds_std`` over the
        per-seed means), ``collisions``, ``episodes``, ``routes``, ``seeds`` and
        ``infractions`` (counts per type).
    """
    if not records:
        raise ValueError("aggregate expected at least one episode record, got none")
    seeds = sorted({int(r["seed"]) for r in records})
    routes = sorted({str(r["route"]) for r in records})
    total_km = float(sum(r["km"] for r in records))
    counts: Counter[str] = Counter()
    for r in records:
        counts.update(infraction_counts(r["infractions"]))
    collisions = int(sum(counts[t] for t in COLLISION_TYPES))
    per_seed_ds = [
        float(np.mean([r["driving_score"] for r in records if int(r["seed"]) == s])) for s in seeds
    ]
    return {
        "km": total_km / len(seeds),
        "col_per_km": collisions / total_km if total_km > 0 else float("nan"),
        "rc": float(np.mean([r["route_completion"] for r in records])),
        "is": float(np.mean([r["infraction_penalty"] for r in records])),
        "is_product": float(
            np.mean(
                [
                    r.get(
                        "infraction_penalty_product", infraction_penalty_product(r["infractions"])
                    )
                    for r in records
                ]
            )
        ),
        "ds": float(np.mean([r["driving_score"] for r in records])),
        "ds_std": float(np.std(per_seed_ds)),
        "collisions": collisions,
        "episodes": len(records),
        "routes": len(routes),
        "seeds": seeds,
        "infractions": dict(sorted(counts.items())),
    }
