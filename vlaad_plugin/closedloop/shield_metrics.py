"""How a risk shield did, and where its threshold goes: read off closed-loop episode records.

**Labels.** Tick ``t`` of an episode is *positive* when a collision happens within the horizon
after it: a collision logged at tick ``c`` (the rollout counts ticks from 1 after each step, so
it happened in step ``c - 1``) makes ticks ``c - horizon .. c - 1`` positive.

**Threshold** (`calibrate_thresholds`), over the ticks of episodes driven on the *training*
configurations (never the evaluation routes), by one of three rules (`THRESHOLD_RULES`):

- ``"youden"`` (`youden_threshold`): the risk level that maximises Youden's J = TPR - FPR of
  "risk >= threshold" against those labels; ties go to the higher threshold (fewer
  interventions). No positive or no negative tick, or no level with J > 0: no threshold.
- ``"budget"`` (`budget_threshold`): the *lowest* threshold (the most recall) whose simulated
  intervention rate is <= an intervention budget (e.g. 0.10). The rate is the shield's own state
  machine (`vlaad_plugin.shield.RiskShield`: threshold, hysteresis, minimum hold) replayed over
  the recorded traces (`replay_rates`), so it counts the held ticks too. No level within the
  budget: no threshold.
- ``"driven"``: the budget rule's threshold is only the start of an ascending ladder
  (`driven_ladder`: it, then the calibration risk quantiles at 1 - budget/2, 1 - budget/4, ...)
  that the caller *drives*: the shield in closed loop on the same training configurations
  (`vlaad_plugin.pipeline.diagnosis`; no simulation here). A replayed shield under-counts its
  overrides: braking keeps the time to collision short, and the shielded car outlives its
  unshielded twin. Given the driven rate of each candidate, the threshold is the first that fits
  the budget (`driven_threshold`); none fits: the last, marked as not ``within_budget``.

No threshold is ``None``, and the caller says which default it used. Either rule reports the
replayed shield at its threshold (`replay_summary`): intervention rate, tick recall (positive
ticks overridden), the share of overridden ticks that are false, and event recall (collisions
with an override within the horizon before them).

**Interventions** (`intervention_summary`): the intervention rate is the fraction of ticks
overridden; an override at tick ``t`` is a *false intervention* when the same route and seed
driven without the shield (the baseline row: the same episode up to the first override, the sim
is deterministic) has no collision within the horizon after ``t``. Also reported: the share of
shielded episodes whose unshielded twin never collided (``false_episode_rate``). Beside them
(additive): ``unjudged_interventions``, overrides at ticks at or after the twin's end (the shielded
car outlived it: no label exists there, and they count as false above), and the intervention rate
over the ticks the twin also drove (``paired_ticks``, ``paired_intervention_rate``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vlaad_plugin.closedloop.metrics import COLLISION_TYPES  # contacts (``stuck`` is not)
from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.shield import RiskShield, ShieldConfig, default_release
from vlaad_plugin.sim.oracle import DEFAULT_HORIZON_S
from vlaad_plugin.training.metrics import roc_auc
from vlaad_plugin.training.streaming import average_precision

__all__ = [
    "THRESHOLD_RULES",
    "DEFAULT_BUDGET",
    "DEFAULT_SHIELD_RULE",
    "budget_threshold",
    "calibrate_thresholds",
    "collision_steps",
    "collision_within",
    "driven_ladder",
    "driven_threshold",
    "first_contact_s",
    "horizon_ticks",
    "intervention_summary",
    "replay_rates",
    "replay_shield",
    "replay_summary",
    "shield_episode",
    "tick_matched_auc",
    "warning_summary",
    "youden_threshold",
]


THRESHOLD_RULES = ("youden", "budget", "driven")
"""How `calibrate_thresholds` picks a shield threshold (see the module docstring)."""
DEFAULT_BUDGET = 0.10
"""The ``"budget"`` rule's default intervention budget: the issue's target is stated at 10 %."""
DEFAULT_SHIELD_RULE = "budget"
"""The rule the diagnosis rows use unless told otherwise (Youden picked 70 % / 39 % overrides)."""
DRIVEN_LADDER_SIZE = 6
"""At most this many candidates the ``"driven"`` rule drives (the replayed threshold included)."""
MIN_THRESHOLD = 1e-3
"""The lowest threshold either rule returns (a shield's threshold must be > 0)."""


def horizon_ticks(control_hz: float, horizon_s: float = DEFAULT_HORIZON_S) -> int:
    """The horizon in control ticks (rounded up)."""
    return int(math.ceil(horizon_s * control_hz - 1e-9))


def collision_steps(record: Mapping[str, Any]) -> list[int]:
    """0-based step index of each contact infraction of an episode record."""
    return sorted(
        int(inf["tick"]) - 1
        for inf in record.get("infractions", [])
        if inf.get("type") in COLLISION_TYPES and "tick" in inf
    )


def first_contact_s(
    records: Sequence[Mapping[str, Any]], control_hz: float, *, after_tick: int = 0
) -> list[float]:
    """Per episode that made contact, the time of its first contact after tick ``after_tick``
    (step ``c`` happened at ``(c + 1) / control_hz``); at or below 0: before that tick."""
    firsts = [steps[0] for steps in map(collision_steps, records) if steps]
    return [(c + 1 - after_tick) / control_hz for c in firsts]


def collision_within(n_ticks: int, steps: Sequence[int], horizon_ticks: int) -> np.ndarray:
    """``(n_ticks,)`` bool: a collision step ``c`` with ``t <= c < t + horizon_ticks``."""
    label = np.zeros(int(n_ticks), bool)
    for c in steps:
        label[max(0, c - horizon_ticks + 1) : min(n_ticks, c + 1)] = True
    return label


def youden_threshold(scores: Any, labels: Any, *, minimum: float = MIN_THRESHOLD) -> dict[str, Any]:
    """The threshold of max Youden's J for "score >= threshold" (ties: the highest).

    Args:
        scores: ``(N,)`` risks in [0, 1].
        labels: ``(N,)`` bool.
        minimum: the lowest threshold returned (a shield's threshold must be > 0).

    Returns:
        ``{"threshold", "j", "tpr", "fpr", "positives", "negatives"}``; ``threshold`` is None
        when there is no positive or no negative, or no threshold has J > 0.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels, dtype=bool).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} must match")
    pos, neg = int(y.sum()), int((~y).sum())
    out: dict[str, Any] = {"positives": pos, "negatives": neg}
    if pos == 0 or neg == 0:
        return {**out, "threshold": None, "j": None, "tpr": None, "fpr": None}
    cands = np.unique(np.maximum(s, minimum))  # ascending
    # the share of positives / negatives scored >= each candidate
    pos_sorted, neg_sorted = np.sort(s[y]), np.sort(s[~y])
    tpr = 1.0 - np.searchsorted(pos_sorted, cands, side="left") / pos
    fpr = 1.0 - np.searchsorted(neg_sorted, cands, side="left") / neg
    j = tpr - fpr
    best = int(np.flatnonzero(j == j.max())[-1])
    if j[best] <= 0.0:  # no level separates the labels better than chance: no threshold
        return {**out, "threshold": None, "j": float(j[best]), "tpr": None, "fpr": None}
    return {
        **out,
        "threshold": float(min(1.0, cands[best])),
        "j": float(j[best]),
        "tpr": float(tpr[best]),
        "fpr": float(fpr[best]),
    }


def _trace(record: Mapping[str, Any], name: str) -> list[float] | None:
    if name == "risk":
        return record.get("risk")
    return (record.get("token_stats") or {}).get("traces", {}).get(name)


def replay_shield(trace: Any, config: ShieldConfig) -> np.ndarray:
    """``(T,)`` bool: the ticks a `RiskShield` of ``config`` overrides over one episode's risks."""
    shield = RiskShield(config=config)
    return np.array([shield.update(r) for r in np.asarray(trace, np.float64)], dtype=bool)


def replay_rates(
    traces: Sequence[Any],
    thresholds: Any,
    *,
    min_hold_ticks: int = DEFAULT_RATES.ticks(0.5),
) -> np.ndarray:
    """The intervention rate of a `RiskShield` at each threshold, replayed over episodes.

    The shield's state machine vectorised over the thresholds (exactly `RiskShield.update`, with
    its default release `vlaad_plugin.shield.default_release`); it resets at each episode.

    Args:
        traces: per-episode risk traces, each ``(T_e,)``.
        thresholds: ``(K,)`` thresholds in (0, 1].
        min_hold_ticks: the shield's minimum hold.

    Returns:
        ``(K,)`` overridden ticks / all ticks (0.0 for no tick).
    """
    thr = np.asarray(thresholds, np.float64).reshape(-1)  # (K,)
    rel = np.array([default_release(float(t)) for t in thr], np.float64)  # (K,)
    overridden = np.zeros(thr.shape, np.int64)
    ticks = 0
    for trace in traces:
        engaged = np.zeros(thr.shape, bool)
        held = np.zeros(thr.shape, np.int64)
        for r in np.asarray(trace, np.float64).reshape(-1):
            engage = ~engaged & (r >= thr)
            release = engaged & (held >= min_hold_ticks) & (r < rel)
            engaged = (engaged & ~release) | engage
            held = np.where(engage, 0, held) + engaged
            overridden += engaged
            ticks += 1
    return overridden / ticks if ticks else np.zeros(thr.shape)


def budget_threshold(
    traces: Sequence[Any],
    budget: float,
    *,
    min_hold_ticks: int = DEFAULT_RATES.ticks(0.5),
    minimum: float = MIN_THRESHOLD,
) -> dict[str, Any]:
    """The lowest threshold whose replayed intervention rate (`replay_rates`) is <= ``budget``.

    The candidates are the traces' own values (floored at ``minimum``): between two of them the
    shield does the same. Returns ``{"threshold", "rate", "budget", "candidates"}``; ``threshold``
    is None when no candidate fits (every level overrides more than the budget).
    """
    if not 0.0 <= budget <= 1.0:
        raise ValueError(f"budget: expected an intervention rate in [0, 1], got {budget!r}")
    values = [np.asarray(t, np.float64).reshape(-1) for t in traces]
    cands = np.unique(np.maximum(np.concatenate(values), minimum)) if values else np.array([])
    cands = cands[cands <= 1.0]
    rates = replay_rates(values, cands, min_hold_ticks=min_hold_ticks)
    fits = np.flatnonzero(rates <= budget)
    out: dict[str, Any] = {"budget": float(budget), "candidates": int(cands.size)}
    if fits.size == 0:
        return {**out, "threshold": None, "rate": None}
    best = int(fits[0])
    return {**out, "threshold": float(cands[best]), "rate": float(rates[best])}


def driven_ladder(
    traces: Sequence[Any],
    start: float | None,
    budget: float,
    *,
    size: int = DRIVEN_LADDER_SIZE,
    minimum: float = MIN_THRESHOLD,
) -> list[float]:
    """The ``"driven"`` rule's candidate thresholds, ascending: ``start``, then risk quantiles.

    After ``start`` (the budget rule's replayed threshold) come the quantiles of the pooled
    calibration risks at 1 - budget/2, 1 - budget/4, ... (the ticks' own values, floored at
    ``minimum``, at most 1), each kept only when above the last kept one; at most ``size`` in all.

    Args:
        traces: per-episode risk traces, each ``(T_e,)``.
        start: the first candidate; None (the budget rule found none): no ladder.
        budget: the intervention budget in [0, 1].
        size: the most candidates.
        minimum: the lowest threshold.

    Returns:
        Strictly increasing thresholds in (0, 1], ``start`` first (empty when ``start`` is None).
    """
    if not 0.0 <= budget <= 1.0:
        raise ValueError(f"budget: expected an intervention rate in [0, 1], got {budget!r}")
    if size < 1:
        raise ValueError(f"size: expected at least 1 candidate, got {size!r}")
    if start is None:
        return []
    values = np.concatenate([np.asarray(t, np.float64).reshape(-1) for t in traces] or [[]])
    ladder = [float(start)]
    if values.size == 0:
        return ladder
    for k in range(1, 53):  # 1 - budget / 2**k reaches 1.0 in float64 by k = 53
        level = 1.0 - budget / 2.0**k
        q = float(min(1.0, max(minimum, np.quantile(values, level, method="higher"))))
        if q > ladder[-1]:
            ladder.append(q)
        if len(ladder) == size or level >= 1.0:
            break
    return ladder


def driven_threshold(ladder: Sequence[Mapping[str, Any]], budget: float) -> dict[str, Any]:
    """The first candidate of a driven ladder whose driven intervention rate is <= ``budget``.

    Args:
        ladder: the candidates driven, ascending: each ``{"threshold", "rate", ...}`` (``rate``:
            interventions / ticks over the driven calibration episodes).
        budget: the intervention budget.

    Returns:
        ``{"threshold", "rate", "index", "within_budget"}``: the first that fits; none fits: the
        last, with ``within_budget`` False; an empty ladder: ``threshold`` None.
    """
    thresholds = [float(c["threshold"]) for c in ladder]
    if any(b <= a for a, b in zip(thresholds, thresholds[1:], strict=False)):
        raise ValueError(f"ladder: expected strictly increasing thresholds, got {thresholds}")
    if not ladder:
        return {"threshold": None, "rate": None, "index": None, "within_budget": False}
    fits = [i for i, c in enumerate(ladder) if float(c["rate"]) <= budget]
    index = fits[0] if fits else len(ladder) - 1
    return {
        "threshold": thresholds[index],
        "rate": float(ladder[index]["rate"]),
        "index": index,
        "within_budget": bool(fits),
    }


def replay_summary(
    traces: Sequence[Any], labels: Sequence[Any], config: ShieldConfig
) -> dict[str, Any]:
    """How a shield of ``config`` would have overridden recorded episodes (`replay_shield`).

    Args:
        traces: per-episode risk traces.
        labels: per-episode ``(T_e,)`` bool, "a collision within the horizon" (`collision_within`).
        config: the shield.

    Returns:
        ``{"intervention_rate", "tick_recall" (positive ticks overridden), "false_share"
        (overridden ticks that are negative), "events", "event_recall" (collision events, i.e.
        runs of positive ticks, with an override in them)}``; a ratio of nothing is None.
    """
    engaged = [replay_shield(t, config) for t in traces]
    ys = [np.asarray(y, bool).reshape(-1) for y in labels]
    on = np.concatenate(engaged) if engaged else np.zeros(0, bool)
    y = np.concatenate(ys) if ys else np.zeros(0, bool)
    events = caught = 0
    for e, lab in zip(engaged, ys, strict=True):
        starts = np.flatnonzero(lab & ~np.r_[False, lab[:-1]])
        ends = np.flatnonzero(lab & ~np.r_[lab[1:], False]) + 1
        for a, b in zip(starts, ends, strict=True):
            events += 1
            caught += int(e[a:b].any())

    def ratio(a: int, b: int) -> float | None:
        return a / b if b else None

    return {
        "intervention_rate": ratio(int(on.sum()), on.size),
        "tick_recall": ratio(int((on & y).sum()), int(y.sum())),
        "false_share": ratio(int((on & ~y).sum()), int(on.sum())),
        "events": events,
        "event_recall": ratio(caught, events),
    }


def calibrate_thresholds(
    records: Sequence[Mapping[str, Any]],
    names: Sequence[str],
    horizon_ticks: int,
    *,
    rule: str = "youden",
    budget: float = DEFAULT_BUDGET,
    min_hold_ticks: int = DEFAULT_RATES.ticks(0.5),
    driven: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
) -> dict[str, dict[str, Any]]:
    """A shield threshold per risk trace over the ticks of ``records`` (training episodes).

    Args:
        records: episode records with per-tick traces: ``"risk"`` (the rollout's token trace)
            or ``token_stats["traces"][name]`` (`vlaad_plugin.adapters.shield.TracedAgent`).
        names: which traces to calibrate.
        horizon_ticks: the label horizon in ticks.
        rule: ``"youden"`` (`youden_threshold`), ``"budget"`` (`budget_threshold`) or
            ``"driven"`` (the module docstring).
        budget: the ``"budget"`` / ``"driven"`` rules' intervention budget (a fraction of ticks).
        min_hold_ticks: the shield's minimum hold (the budget replay and `replay_summary`).
        driven: the ``"driven"`` rule's driven candidates per name (a prefix of its ``ladder``,
            each ``{"threshold", "rate", ...}``); a name without them keeps the ladder's start.

    Returns:
        Per name: ``rule``, ``threshold`` (the rule's; None: none found), ``positives``,
        ``negatives``, ``episodes``, ``horizon_ticks``; the youden rule's ``j`` / ``tpr`` /
        ``fpr``, or the budget rule's ``budget`` / ``rate`` / ``candidates`` with Youden's point
        under ``youden``; the driven rule has the budget rule's keys, its replayed point under
        ``replayed`` (``threshold``, ``rate``), the candidates under ``ladder``, the driven ones
        under ``driven`` (None: not driven) and ``within_budget`` (`driven_threshold`), with
        ``rate`` the driven rate at ``threshold``; ``replay`` (`replay_summary` at the
        threshold, absent without one); and ``warning`` (`warning_summary`).
    """
    if rule not in THRESHOLD_RULES:
        raise ValueError(f"rule: expected one of {THRESHOLD_RULES}, got {rule!r}")
    out = {}
    for name in names:
        scores, labels = _scores_labels(records, name, horizon_ticks)
        result = youden_threshold(np.concatenate(scores), np.concatenate(labels))
        result = {**result, "rule": rule}
        if rule in ("budget", "driven"):  # Youden's point is kept beside it, for comparison
            youden = {k: result.pop(k) for k in ("threshold", "j", "tpr", "fpr")}
            found = budget_threshold(scores, budget, min_hold_ticks=min_hold_ticks)
            result = {**result, **found, "youden": youden}
        if rule == "driven":
            result.update(_driven(result, scores, budget, (driven or {}).get(name)))
        result.update(episodes=len(scores), horizon_ticks=int(horizon_ticks))
        if result["threshold"] is not None:
            config = ShieldConfig(threshold=result["threshold"], min_hold_ticks=min_hold_ticks)
            result["replay"] = replay_summary(scores, labels, config)
        result["warning"] = _warning(scores, labels)
        out[name] = result
    return out


def _scores_labels(
    records: Sequence[Mapping[str, Any]], name: str, horizon_ticks: int
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per episode carrying a ``name`` trace: its ``(T_e,)`` risks and ``(T_e,)`` labels."""
    scores, labels = [], []
    for rec in records:
        trace = _trace(rec, name)
        if not trace:
            continue
        scores.append(np.asarray(trace, np.float64))
        labels.append(collision_within(len(trace), collision_steps(rec), horizon_ticks))
    if not scores:
        raise ValueError(f"no episode record carries a {name!r} risk trace")
    return scores, labels


def warning_summary(
    records: Sequence[Mapping[str, Any]], name: str, horizon_ticks: int, *, from_tick: int = 0
) -> dict[str, Any]:
    """How well the ``name`` trace warns of the collisions of the episodes it was recorded on.

    Args:
        records: episode records with per-tick traces (as `calibrate_thresholds` reads them);
            the labels are each record's own collisions. None at all: nothing scored.
        name: ``"risk"`` (the rollout's token trace) or a ``token_stats["traces"]`` name.
        horizon_ticks: the label horizon in ticks.
        from_tick: score only the ticks from this one on in each episode (e.g. once a token's
            window holds real frames only); the labels are those of the whole episode.

    Returns:
        ``{"auc", "ap", "ticks", "positives", "episodes", "auc_clock", "auc_tick_matched"}``:
        the ROC AUC and average precision of the per-tick risk against "a collision within the
        horizon" (None when every tick scored has the same label); ``episodes`` counts those
        with a tick scored; ``auc_clock`` is the AUC the episode clock alone reaches (risk =
        minus the tick: crashes come early), ``auc_tick_matched`` the `tick_matched_auc` of the
        trace (the clock taken out).
    """
    if isinstance(from_tick, bool) or not isinstance(from_tick, int):
        raise TypeError(f"from_tick: expected an int, got {type(from_tick).__name__}")
    if from_tick < 0:
        raise ValueError(f"from_tick: expected an int >= 0, got {from_tick}")
    if not records:  # e.g. a split that kept no episode: nothing scored
        return _warning([], [])
    scores, labels = _scores_labels(records, name, horizon_ticks)
    kept = [(s[from_tick:], y[from_tick:]) for s, y in zip(scores, labels, strict=True)]
    kept = [(s, y) for s, y in kept if s.size]
    return _warning([s for s, _ in kept], [y for _, y in kept])


def _pairs_won(pos: np.ndarray, neg: np.ndarray) -> float:
    """Over all (positive, negative) pairs: 1 for each pair the positive outscores, 1/2 a tie."""
    neg = np.sort(neg)
    below = np.searchsorted(neg, pos, side="left")  # negatives strictly lower
    upto = np.searchsorted(neg, pos, side="right")  # ... or equal
    return float(below.sum() + 0.5 * (upto - below).sum())


def tick_matched_auc(scores: Sequence[np.ndarray], labels: Sequence[np.ndarray]) -> float | None:
    """The ROC AUC over positive/negative pairs of ticks at the *same* time since their episode's
    start: the share of such pairs whose positive tick has the higher risk (ties 1/2).

    Closed-loop crashes cluster early in an episode, so the plain per-tick AUC rewards any trace
    that only falls with the episode clock; matching the pairs by tick takes the clock out (any
    trace that is a function of the tick alone scores exactly 0.5). None: no tick has both
    labels.
    """
    longest = max((len(y) for y in labels), default=0)
    won = pairs = 0.0
    for t in range(longest):
        at = [(s[t], y[t]) for s, y in zip(scores, labels, strict=True) if t < len(y)]
        s_t = np.array([v for v, _ in at], np.float64)  # (E_t,)
        y_t = np.array([lab for _, lab in at], bool)  # (E_t,)
        n_pos = int(y_t.sum())
        if 0 < n_pos < y_t.size:
            won += _pairs_won(s_t[y_t], s_t[~y_t])
            pairs += n_pos * (y_t.size - n_pos)
    return won / pairs if pairs else None


def _warning(scores: Sequence[np.ndarray], labels: Sequence[np.ndarray]) -> dict[str, Any]:
    s = np.concatenate(scores) if scores else np.zeros(0)  # (N,) over all ticks
    y = np.concatenate(labels) if labels else np.zeros(0, bool)  # (N,)
    pos = int(y.sum())
    separable = 0 < pos < y.size
    clock = [-np.arange(len(lab), dtype=np.float64) for lab in labels]  # earlier = riskier
    return {
        "auc": roc_auc(y, s) if separable else None,
        "ap": average_precision(y, s) if separable else None,
        "ticks": int(y.size),
        "positives": pos,
        "episodes": len(scores),
        # the time since the start alone, as a risk (earlier = riskier): the plain AUC's floor
        "auc_clock": roc_auc(y, np.concatenate(clock)) if separable else None,
        "auc_tick_matched": tick_matched_auc(scores, labels),
    }


def _driven(
    replayed: Mapping[str, Any],
    scores: Sequence[Any],
    budget: float,
    rows: Sequence[Mapping[str, Any]] | None,
) -> dict[str, Any]:
    """The driven rule's keys from the budget rule's result and the driven candidates."""
    ladder = driven_ladder(scores, replayed["threshold"], budget)
    out: dict[str, Any] = {
        "replayed": {"threshold": replayed["threshold"], "rate": replayed["rate"]},
        "ladder": ladder,
        "driven": None,
        "within_budget": replayed["threshold"] is not None,
    }
    if rows is None:  # not driven (yet): the ladder's start, the replayed point
        return out
    got = [float(r["threshold"]) for r in rows]
    if got != ladder[: len(got)]:
        raise ValueError(f"driven: expected a prefix of the ladder {ladder}, got thresholds {got}")
    pick = driven_threshold(rows, budget)
    return {
        **out,
        "driven": [dict(r) for r in rows],
        "threshold": pick["threshold"],
        "rate": pick["rate"],
        "within_budget": pick["within_budget"],
    }


def shield_episode(record: Mapping[str, Any]) -> dict[str, Any] | None:
    """The shield's episode log of a record (its ``shield`` key, else the token stats that
    `vlaad_plugin.adapters.shield.ShieldedRisk` fills), or None for an unshielded episode."""
    if record.get("shield") is not None:
        return record["shield"]
    return (record.get("token_stats") or {}).get("shield_episode")


def intervention_summary(
    records: Sequence[Mapping[str, Any]],
    baseline: Sequence[Mapping[str, Any]] | None,
    horizon_ticks: int,
) -> dict[str, Any]:
    """Intervention rate and false interventions of a shielded row (see the module docstring).

    Args:
        records: the shielded row's episode records.
        baseline: the unshielded row's records (paired by route and seed); None: the false
            interventions are judged on the shielded episodes themselves (an undercount of the
            right calls: an avoided collision leaves no label).
        horizon_ticks: the horizon of "a collision within" in ticks.

    Returns:
        ``episodes``, ``ticks``, ``interventions``, ``intervention_rate``,
        ``false_interventions`` (overrides at ticks without a twin collision within the horizon
        after them, the unjudged ones included), ``false_intervention_rate`` (of the
        interventions), ``episodes_with_interventions``, ``false_episode_rate``, ``judged_on``,
        ``horizon_ticks``; and ``unjudged_interventions`` (overrides at ticks at or after the
        twin's end), ``paired_ticks`` (ticks the twin also drove; an episode that never
        intervened and has no twin is left out) and ``paired_intervention_rate`` (overrides
        at those ticks / ``paired_ticks``).
    """
    twins = {(r["route"], r["seed"]): r for r in (baseline or [])}
    ticks = interventions = false = 0
    shielded_eps = false_eps = 0
    unjudged = paired_ticks = paired_interventions = 0
    for rec in records:
        log = shield_episode(rec)
        if log is None:
            raise ValueError(f"record {rec.get('route')}#{rec.get('seed')} has no shield log")
        ticks += int(log["ticks"])
        interventions += int(log["interventions"])
        twin = twins.get((rec["route"], rec["seed"])) if baseline is not None else rec
        if not log["interventions"]:
            if twin is not None:
                paired_ticks += min(int(log["ticks"]), int(twin.get("ticks", log["ticks"])))
            continue
        if twin is None:
            raise ValueError(f"no baseline episode for {rec['route']} seed {rec['seed']}")
        steps = collision_steps(twin)
        n = max(int(log["ticks"]), int(twin.get("ticks", 0)))
        label = collision_within(n, steps, horizon_ticks)
        twin_end = int(twin.get("ticks", log["ticks"]))  # the twin drove ticks 0 .. twin_end - 1
        paired_ticks += min(int(log["ticks"]), twin_end)
        for start, end in log["intervals"]:
            false += int((~label[start:end]).sum())
            unjudged += max(0, int(end) - max(int(start), twin_end))
            paired_interventions += max(0, min(int(end), twin_end) - int(start))
        shielded_eps += 1
        false_eps += int(not steps)
    return {
        "episodes": len(records),
        "ticks": ticks,
        "interventions": interventions,
        "intervention_rate": interventions / ticks if ticks else 0.0,
        "false_interventions": false,
        "false_intervention_rate": false / interventions if interventions else 0.0,
        "episodes_with_interventions": shielded_eps,
        "false_episode_rate": false_eps / shielded_eps if shielded_eps else 0.0,
        "judged_on": "baseline" if baseline is not None else "shielded episodes",
        "horizon_ticks": int(horizon_ticks),
        "unjudged_interventions": unjudged,
        "paired_ticks": paired_ticks,
        "paired_intervention_rate": (paired_interventions / paired_ticks if paired_ticks else 0.0),
    }
