"""The levers of `vlaad levers`: named changes of the fine-tuning recipe, and their rows.

``--levers`` spells them (`parse_levers`); `levers.measure_levers` runs them. The levers
(`ATOMS`; combine with ``+``, e.g. ``set4x+lr100``; the paper's recipe is none):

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
``ep4x``     4 x the fine-tuning epochs (20 instead of the paper's 5, so 4 x the optimiser
             steps) on the same set, order and seed; like a set lever, it fine-tunes its own
             no-token row (the paper's has 5 epochs) and its rows compare with that one
``reseed1``  the paper's recipe with another fine-tuning order: the shuffling and dropout seed
             plus 1 (``reseed2``: plus 2), its own no-token row included. Nothing but the draw
             changes, so its rows measure how far a fine-tuned checkpoint moves by chance
``wloss10``  a risk-weighted loss: each fine-tuning state's loss weighted ``1 + 9 r`` by the
             row's own risk r (a state at risk 1 weighs 10 x one at risk 0), normalised to mean
             1 over the set (`recipes.tfpp.training.risk_sample_weight`), so the near-collision
             states get more of the gradient; the placebo row is weighted by its deranged risk,
             and the no-token row (the run's) stays unweighted
``pretok``   the token from the start: every row pretrains its own checkpoint on the run's
             demonstrations with the run's recipe and seed, its risk input injected before the
             first step (zero-initialised, so exact at init) and fed its risk source over the
             demonstrations, then fine-tunes from it as the paper does. The risk weights then
             learn over pretraining's steps too, not only the fine-tune's 55. Every row's
             pretraining runs with the cross-attention dropout off (`same_dropout_masks`), its
             own no-token row included (its control: pretrained without a risk, the same masks)
``selfdagger`` with ``pretok`` (``pretok+selfdagger``): each row's fine-tuning set has DAgger
             episodes of its *own* pretrained checkpoint, driven with its own risk source (the
             oracle's, the VLAAD-MIL token's; the no-token row without one), labelled by the
             expert, beside the run's expert episodes (same episodes and seeds as the run's
             set). So the set holds the states where the token policy itself brakes or stops,
             with the expert's plan from there (when to move on). No placebo row: a placebo
             has no risk to replay outside the evaluation episodes. Combines with ``dagger8x``
             and ``daggerlen4x``
``daggerlen4x`` DAgger episodes 4 x as long (24 s instead of the quick preset's 6), the same
             episodes and seeds: they reach the later parts of a scenario, where a policy slows
             or stops before a merge or a junction; a set lever, combinable with ``selfdagger``
=========== ===========================================================================

A lever's rows (``:oracle+mil``; default `DEFAULT_ROWS`, with ``no_token`` added for a set lever)
are ``oracle`` (the diagnosis row's privileged risk, `vlaad_plugin.recipes.diagnosis`), ``mil``
(the run's VLAAD-MIL token), ``placebo`` (the VLAAD-MIL risk of other episodes, as the diagnosis
row: fine-tuned on the set's deranged MIL risk, driven with the run's ``finetune_vlaad_mil``
evaluation traces, deranged; it tells information from "one more input") and ``no_token`` (only
with a lever that changes the no-token recipe too, a set, frame, epoch, reseed or pretok lever:
otherwise it is the run's own row, which no risk lever changes). Every cell is compared,
route-paired (one-sided Wilcoxon and a bootstrap ci95 over routes, `vlaad_plugin.closedloop.stats`),
with the matching no-token row: the run's ``finetune_no_token``, or the lever's own.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from vlaad_plugin.pipeline.lever_results import PAPER
from vlaad_plugin.policies.tfpp import MAX_FRAME_HISTORY
from vlaad_plugin.recipes.base import RISK_INPUTS
from vlaad_plugin.strict import StrictConfig, check_bool, check_choice, check_float, check_int
from vlaad_plugin.windows import MAX_RISK_HISTORY

__all__ = ["ATOMS", "DEFAULT_ROWS", "LEVER_ROWS", "Lever", "merged", "parse_levers"]

ATOMS: dict[str, dict[str, Any]] = {
    "lr10": {"risk_lr_scale": 10.0},
    "lr100": {"risk_lr_scale": 100.0},
    "logit": {"risk_input": "logit"},
    "hist4": {"risk_history": 4},
    "frames2": {"policy_frames": 2},
    "set4x": {"set_scale": 4},
    "dagger8x": {"dagger_scale": 8},
    "daggerlen4x": {"dagger_seconds_scale": 4},
    "ep4x": {"epoch_scale": 4},
    "reseed1": {"seed_offset": 1},
    "reseed2": {"seed_offset": 2},
    "wloss10": {"risk_weight": 9.0},
    "pretok": {"risk_pretrain": True},
    "selfdagger": {"own_dagger": True},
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


def _own_set(fields: Mapping[str, Any]) -> bool:
    """Do a lever's fields (`ATOMS`' values) give it a fine-tuning set of its own?"""
    scales = ("set_scale", "dagger_scale", "dagger_seconds_scale")
    return any(fields.get(name, 1) > 1 for name in scales)


def _pretrains(fields: Mapping[str, Any]) -> bool:
    """Do a lever's fields give it a policy of its own to pretrain (more frames per tick)?"""
    return fields.get("policy_frames", 1) > 1


def _own_control(fields: Mapping[str, Any]) -> bool:
    """Do a lever's fields change the no-token row's recipe too (its set, its checkpoint, its
    epochs or its seed), so that it needs a no-token row of its own as its control?"""
    return (
        _own_set(fields)
        or _pretrains(fields)
        or fields.get("risk_pretrain", False)
        or fields.get("epoch_scale", 1) > 1
        or fields.get("seed_offset", 0) > 0
    )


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
        dagger_seconds_scale: each DAgger episode's length times this (1: the run's).
        epoch_scale: the fine-tuning epochs times this (1: the paper's 5).
        seed_offset: added to the fine-tune's shuffling and dropout seed (0: the run's).
        risk_weight: the risk rows' loss weight per state is ``1 + risk_weight * r``, mean 1
            (0: the paper, unweighted).
        risk_pretrain: every row pretrains its own checkpoint, with its risk input from the
            first step (False: the paper, the run's pretrained checkpoint).
        own_dagger: every row's DAgger episodes are driven by its own pretrained checkpoint with
            its risk source (needs ``risk_pretrain``; False: the run's set).
        rows: `LEVER_ROWS` keys to fine-tune and evaluate.
    """

    name: str
    risk_lr_scale: float = 1.0
    risk_input: str = "probability"
    risk_history: int = 1
    policy_frames: int = 1
    set_scale: int = 1
    dagger_scale: int = 1
    dagger_seconds_scale: int = 1
    epoch_scale: int = 1
    seed_offset: int = 0
    risk_weight: float = 0.0
    risk_pretrain: bool = False
    own_dagger: bool = False
    rows: tuple[str, ...] = DEFAULT_ROWS

    def __post_init__(self) -> None:
        check_float(self, "risk_lr_scale", minimum=0.0, inclusive=False)
        check_choice(self, "risk_input", RISK_INPUTS)
        check_int(self, "risk_history", minimum=1, maximum=MAX_RISK_HISTORY)
        check_int(self, "policy_frames", minimum=1, maximum=MAX_FRAME_HISTORY)
        check_int(self, "set_scale", minimum=1)
        check_int(self, "dagger_scale", minimum=1)
        check_int(self, "dagger_seconds_scale", minimum=1)
        check_int(self, "epoch_scale", minimum=1)
        check_int(self, "seed_offset", minimum=0)
        check_float(self, "risk_weight", minimum=0.0)
        check_bool(self, "risk_pretrain")
        check_bool(self, "own_dagger")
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
        injection = (self.risk_input, self.risk_history, self.policy_frames)
        if self.risk_pretrain and injection != ("probability", 1, 1):
            raise ValueError(
                f"lever {self.name!r}: pretok pretrains with the paper's injection (the "
                "probability, one value, one frame); it does not combine with logit, hist4 or "
                "frames2"
            )
        if self.own_dagger and not self.risk_pretrain:
            raise ValueError(
                f"lever {self.name!r}: selfdagger drives each row's own pretrained checkpoint "
                "(without pretok that is the run's, and the set the run's); use pretok+selfdagger"
            )
        if self.own_dagger and "placebo" in rows:
            raise ValueError(
                f"lever {self.name!r}: selfdagger has no placebo row (a placebo has no risk to "
                "replay in DAgger episodes, only in the evaluation episodes); leave it out"
            )
        own = {"no_token": self.own_control, "baseline": self.pretrains}
        for row, needed in own.items():
            if not needed and row in rows:
                raise ValueError(
                    f"lever {self.name!r}: its {row} row would be the run's own "
                    f"{LEVER_ROWS[row][0]} (only a set, frame, epoch, reseed or pretok lever, "
                    "e.g. set4x, changes finetune_no_token and only a frame lever, e.g. "
                    "frames2, the baseline); leave it out"
                )
            if needed and row not in rows:
                raise ValueError(f"lever {self.name!r}: it needs its own {row} row (its control)")
        recipe = (
            self.risk_lr_scale,
            self.risk_input,
            self.risk_history,
            self.policy_frames,
            self.risk_weight,
        )
        if not self.own_control and recipe == (1.0, "probability", 1, 1, 0.0):
            raise ValueError(f"lever {self.name!r} changes nothing: it is the run's own recipe")

    @property
    def own_set(self) -> bool:
        """A set lever: it fine-tunes on a set of its own (and its own ``no_token`` row), one for
        all its rows (a ``selfdagger`` lever's are per row: `sets_each`)."""
        return _own_set(vars(self)) and not self.own_dagger

    @property
    def own_control(self) -> bool:
        """It fine-tunes its own ``no_token`` row, its control (a set, frame, epoch, reseed or
        pretok lever)."""
        return _own_control(vars(self))

    @property
    def pretrains_each(self) -> bool:
        """A ``pretok`` lever: every row pretrains its own checkpoint, with its risk input."""
        return self.risk_pretrain

    @property
    def pretrains(self) -> bool:
        """A frame lever: it pretrains its own checkpoint (its ``baseline`` row)."""
        return _pretrains(vars(self))

    @property
    def sets_each(self) -> bool:
        """A ``selfdagger`` lever: every row fine-tunes on a set of its own DAgger episodes."""
        return self.own_dagger

    @property
    def data_name(self) -> str:
        """The fine-tuning set it trains on: ``"run"``, ``"set<k>x"``, ``"dagger<k>x"``,
        ``"daggerlen<k>x"`` or several joined by ``+``."""
        scales = (
            ("set", self.set_scale),
            ("dagger", self.dagger_scale),
            ("daggerlen", self.dagger_seconds_scale),
        )
        return "+".join(f"{kind}{k}x" for kind, k in scales if k > 1) or "run"

    def cell(self, row: str) -> str:
        """A cell's name in the results: ``"<lever>/<the run's row name>"``."""
        return f"{self.name}/{LEVER_ROWS[row][0]}"

    def control(self) -> str:
        """The no-token row its cells are compared with."""
        if not self.own_control:
            return f"{PAPER}/finetune_no_token"
        return self.cell("no_token")


def parse_levers(spec: str | Sequence[str]) -> list[Lever]:
    """``"lr100:oracle,logit:mil,set4x"`` (or its items) -> levers, in the order given.

    Each item is ``ATOM[+ATOM...][:ROW[+ROW...]]`` (`ATOMS`, `LEVER_ROWS`); without rows a lever
    gets `DEFAULT_ROWS`; a set or epoch lever always gets ``no_token`` (first), a frame lever
    ``baseline`` and ``no_token``. Unknown names, one field set twice and repeated cells are
    errors that list the valid spellings.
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
        if _own_control(fields) and "no_token" not in rows:
            rows = ("no_token", *rows)  # its control: its own set, checkpoint or epochs
        if frames and "baseline" not in rows:
            rows = ("baseline", *rows)  # a frame lever's own pretrained checkpoint
        levers[name] = Lever(name=name, rows=rows, **fields)
    return list(levers.values())


def merged(previous: Sequence[Lever], levers: Sequence[Lever]) -> list[Lever]:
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
