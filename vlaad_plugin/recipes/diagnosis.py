"""The diagnosis and shield rows (issue 15): which risk each row gets, and their closed-loop agents.

Four optional rows beside the paper's four, each trained or driven exactly like its token
counterpart (same states, order, steps, seed, injection); only the risk differs:

========================== =====================================================================
``finetune_oracle``        fine-tuned on, and driven with, the oracle risk: a privileged causal
                           risk from the simulator's current state (`vlaad_plugin.sim.oracle`):
                           what a perfect scorer could give under this recipe
``finetune_placebo``       fine-tuned on, and driven with, the VLAAD-MIL risk of *another*
                           episode (`vlaad_plugin.placebo`): "one more input, a few more
                           parameters", without information
``baseline_shield``        the pretrained policy behind a risk shield on the VLAAD-MIL token
                           (`vlaad_plugin.adapters.shield`), no training
``baseline_oracle_shield`` the same shield on the oracle risk
========================== =====================================================================

The fine-tuning sets record the oracle risk of every stored state (column `ORACLE_COLUMN`); the
placebo of the set deranges its episodes (seed `placebo_seed`), the placebo at evaluation
deranges the evaluation episodes of the ``finetune_vlaad_mil`` row (their recorded risk traces).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlaad_plugin._io import atomic_write_json
from vlaad_plugin.closedloop.tables import DIAGNOSIS_ROWS as ROW_RISKS
from vlaad_plugin.closedloop.tables import SHIELD_ROWS as SHIELD_ROW_NAMES
from vlaad_plugin.placebo import PlaceboToken, placebo_assignment, placebo_risk
from vlaad_plugin.sim.oracle import OracleToken

__all__ = [
    "DIAGNOSIS_FINETUNE_ROWS",
    "DIAGNOSIS_ROWS",
    "ORACLE_COLUMN",
    "PLACEBO_DONOR_ROW",
    "SHIELD_ROWS",
    "BoundTokenAgent",
    "SwappedTokenAgentFactory",
    "diagnosis_risk",
    "parse_rows",
    "placebo_seed",
    "row_dir",
    "write_placebo_traces",
]

DIAGNOSIS_FINETUNE_ROWS: tuple[tuple[str, str], ...] = tuple(
    (row, kind) for row, kind in ROW_RISKS.items() if row not in SHIELD_ROW_NAMES
)
"""``(row, "oracle" | "placebo")`` of the fine-tuned diagnosis rows."""
SHIELD_ROWS: tuple[tuple[str, str], ...] = tuple((row, ROW_RISKS[row]) for row in SHIELD_ROW_NAMES)
"""``(row, "token" | "oracle")`` of the shield rows."""
DIAGNOSIS_ROWS: tuple[str, ...] = tuple(ROW_RISKS)
ORACLE_COLUMN = "oracle_risk"
"""The fine-tuning sets' column with the oracle risk of every stored state."""
PLACEBO_DONOR_ROW = "finetune_vlaad_mil"
"""The row whose evaluation risk traces the placebo row replays (deranged)."""


def parse_rows(rows: str | Iterable[str] | None) -> tuple[str, ...]:
    """``"all"`` / ``"none"`` / a comma list / names -> the diagnosis rows, in `DIAGNOSIS_ROWS`
    order (an unknown name is an error listing the valid ones)."""
    if rows is None:
        return ()
    names = [r.strip() for r in rows.split(",")] if isinstance(rows, str) else list(rows)
    names = [n for n in names if n]
    if names in (["all"], ["ALL"]):
        return DIAGNOSIS_ROWS
    if names in ([], ["none"]):
        return ()
    unknown = sorted(set(names) - set(DIAGNOSIS_ROWS))
    if unknown:
        raise ValueError(
            f"unknown diagnosis row(s) {unknown}; expected 'all', 'none' or some of "
            f"{list(DIAGNOSIS_ROWS)}"
        )
    return tuple(r for r in DIAGNOSIS_ROWS if r in names)


def row_dir(ctx: Any, row: str) -> Path:
    """Where a row's checkpoint lives: the context's, or beside the pretrained one."""
    return Path(ctx.policy_dirs.get(row) or Path(ctx.policy_dirs["baseline"]).parent / row)


def placebo_seed(seed: int) -> int:
    """The placebo derangements' seed for a pipeline seed."""
    return 15_000 + int(seed)


def diagnosis_risk(
    kind: str,
    data: Mapping[str, Any],
    *,
    mil_risk: np.ndarray | None = None,
    episode: np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    """The per-state risk of a diagnosis fine-tuning row, ``(N,)`` float32.

    Args:
        kind: ``"oracle"`` (the set's `ORACLE_COLUMN`) or ``"placebo"``.
        data: the fine-tuning set's columns.
        mil_risk: ``(N,)`` the VLAAD-MIL token's risk of every state (placebo).
        episode: ``(N,)`` episode ids of the states, grouped (placebo; default ``data["episode"]``).
        seed: the pipeline seed (`placebo_seed`).
    """
    if kind == "oracle":
        if ORACLE_COLUMN not in data:
            raise KeyError(
                f"the fine-tuning set has no {ORACLE_COLUMN!r} column: it was collected before the "
                "oracle was recorded; re-run it (vlaad demo --redo finetune_data)"
            )
        return np.asarray(data[ORACLE_COLUMN], dtype=np.float32).reshape(-1)
    if kind == "placebo":
        if mil_risk is None:
            raise ValueError("the placebo needs mil_risk (the VLAAD-MIL risk of every state)")
        ep = np.asarray(data["episode"] if episode is None else episode).reshape(-1)
        return placebo_risk(np.asarray(mil_risk).reshape(-1), ep, placebo_seed(seed))
    raise ValueError(f"diagnosis risk: expected 'oracle' or 'placebo', got {kind!r}")


def write_placebo_traces(
    donor_records: Sequence[Mapping[str, Any]], path: str | Path, seed: int
) -> dict[str, Any]:
    """Derange the donor row's evaluation episodes: ``{episode_seed: another episode's risk}``.

    Written as JSON to ``path`` (keys: the env reset seeds, which the `PlaceboToken` looks up).
    """
    traces = {int(r["episode_seed"]): r.get("risk") for r in donor_records}
    missing = [k for k, v in traces.items() if not v]
    if missing:
        raise ValueError(f"placebo donors: episodes {missing[:5]} have no recorded risk trace")
    donors = placebo_assignment(list(traces), placebo_seed(seed))
    out = {str(k): traces[donors[k]] for k in traces}
    atomic_write_json(Path(path), out)
    return {"episodes": len(out), "donor_row": PLACEBO_DONOR_ROW, "seed": placebo_seed(seed)}


class BoundTokenAgent:
    """An agent whose token was swapped for an env-bound source (oracle / placebo): binds the env
    before each tick; ``token`` is the inner agent's (so the rollout times and records it)."""

    def __init__(self, agent: Any, source: Any) -> None:
        self.agent = agent
        self.source = source

    @property
    def token(self) -> Any:
        return self.agent.token

    @token.setter
    def token(self, value: Any) -> None:
        self.agent.token = value

    def reset(self) -> None:
        self.agent.reset()

    def act(self, env: Any, frame: Any) -> Any:
        self.source.bind(env)
        return self.agent.act(env, frame)


@dataclass(frozen=True)
class SwappedTokenAgentFactory:
    """A recipe's token-row agent with its token replaced by the oracle or the placebo.

    Attributes:
        agent: the recipe's factory of the row's agent *with* a token (``scorer_dir`` set, so the
            policy's risk input is wired; the token it builds is replaced).
        source: ``"oracle"`` or ``"placebo"``.
        traces: the placebo's `write_placebo_traces` file.
    """

    agent: Any
    source: str
    traces: str | None = None

    def __post_init__(self) -> None:
        if self.source not in ("oracle", "placebo"):
            raise ValueError(f"source: expected 'oracle' or 'placebo', got {self.source!r}")
        if (self.source == "placebo") != (self.traces is not None):
            raise ValueError("a placebo agent needs traces=, an oracle agent none")

    @property
    def policy_dir(self) -> str | None:
        """The wrapped agent's checkpoint (`closedloop.rollout.cached_agent` rebuilds on change)."""
        return getattr(self.agent, "policy_dir", None)

    def build(self) -> BoundTokenAgent:
        agent = self.agent.build()
        if self.source == "oracle":
            source: Any = OracleToken()
        else:
            raw = json.loads(Path(self.traces).read_text())
            source = PlaceboToken({int(k): v for k, v in raw.items()})
        agent.token = source
        return BoundTokenAgent(agent, source)
