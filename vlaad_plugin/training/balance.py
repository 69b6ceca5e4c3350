"""Who drove: measuring and removing the agent-identity confound of a clip dataset (numpy only).

highway-Collide's collision clips come from the failing agent and its normal clips from the
expert, so "which agent drove" alone predicts the label. `agent_confound` measures how well it
does (the AUC of the agent's in-sample collision share as a score: 0.5 = no confound);
`balance_by_agent` keeps every collision clip and subsamples the normal clips so each agent's
share among normal clips equals its share among collision clips (an agent without collisions
keeps no normal clip), which makes that AUC 0.5. `keep_collision_types` keeps only the
collisions of some kinds (e.g. the contacts a brake can prevent, not the road departures).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vlaad_plugin.data.manifest import INFRACTION_TYPES
from vlaad_plugin.training import metrics as M

__all__ = ["agent_confound", "balance_by_agent", "keep_collision_types"]


def _agents(records: Sequence, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    agents = np.array([str(records[i].agent or "?") for i in idx])
    labels = np.array([records[i].label == "collision" for i in idx], dtype=np.int64)
    return agents, labels


def agent_confound(records: Sequence, idx: np.ndarray) -> dict:
    """Per agent: collision / normal clip counts, and ``agent_auc`` (NaN with one class)."""
    idx = np.asarray(idx, dtype=np.int64)
    agents, labels = _agents(records, idx)
    counts, share = {}, {}
    for a in sorted(set(agents.tolist())):
        m = agents == a
        counts[a] = {"collision": int(labels[m].sum()), "normal": int((1 - labels[m]).sum())}
        share[a] = labels[m].mean()
    score = np.array([share[a] for a in agents], dtype=np.float64)
    auc = M.roc_auc(labels, score) if 0 < labels.sum() < labels.size else float("nan")
    return {"agent_auc": auc, "counts": counts}


def balance_by_agent(records: Sequence, idx: np.ndarray, seed: int) -> np.ndarray:
    """A subset of ``idx``: all collision clips, normal clips subsampled per agent (seeded).

    The number of normal clips kept is the largest ``n`` such that every agent has
    ``n * share_a`` normal clips to give (``share_a``: its share of the collision clips).
    """
    idx = np.asarray(idx, dtype=np.int64)
    agents, labels = _agents(records, idx)
    pos = labels == 1
    if not pos.any() or pos.all():
        return idx
    names = sorted(set(agents[pos].tolist()))
    share = {a: float(np.mean(agents[pos] == a)) for a in names}
    available = {a: int(np.sum(~pos & (agents == a))) for a in names}
    total = min(available[a] / share[a] for a in names)
    rng = np.random.default_rng(seed)
    keep = [idx[pos]]
    for a in names:
        members = idx[~pos & (agents == a)]
        n = int(np.floor(total * share[a] + 1e-9))
        keep.append(rng.permutation(members)[:n])
    return np.sort(np.concatenate(keep))


def keep_collision_types(records: Sequence, idx: np.ndarray, types: Sequence[str]) -> np.ndarray:
    """A subset of ``idx``: every normal clip, and the collision clips whose
    ``infraction["type"]`` is in ``types`` (a collision clip without an infraction is dropped).

    Raises:
        ValueError: ``types`` is empty or names a type outside
            `vlaad_plugin.data.manifest.INFRACTION_TYPES`.
    """
    types = tuple(types)
    unknown = sorted(set(types) - set(INFRACTION_TYPES))
    if not types or unknown:
        raise ValueError(
            f"collision types: expected a non-empty subset of {INFRACTION_TYPES}, got {list(types)}"
        )
    idx = np.asarray(idx, dtype=np.int64)

    def kept(record) -> bool:
        if record.label != "collision":
            return True
        return (record.infraction or {}).get("type") in types

    return idx[np.array([kept(records[i]) for i in idx], dtype=bool)] if idx.size else idx
