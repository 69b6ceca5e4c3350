"""RiskShield: exact pass-through below the threshold, hysteresis, minimum hold, counters, config."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.shield import RiskShield, ShieldConfig, default_release

risks = st.lists(st.floats(0.0, 1.0), min_size=1, max_size=80)


@st.composite
def shields(draw):
    threshold = draw(st.floats(0.05, 1.0))
    release = draw(st.one_of(st.none(), st.floats(0.0, 1.0).map(lambda r: r * threshold)))
    hold = draw(st.integers(1, 12))
    return RiskShield(threshold, release, hold)


def runs(flags):
    """Lengths of the engaged runs, and whether the last run reached the end of the episode."""
    lengths, current = [], 0
    for flag in flags:
        if flag:
            current += 1
        elif current:
            lengths.append(current)
            current = 0
    return lengths, current


@settings(max_examples=200, deadline=None)
@given(shields(), risks)
def test_state_machine_invariants(shield, sequence):
    c, release = shield.config, shield.config.release_below
    flags = [shield.update(r) for r in sequence]
    previous, held = False, 0
    for risk, now in zip(sequence, flags, strict=True):
        if not previous:
            assert now == (risk >= c.threshold)  # engages exactly at the threshold
        elif now:
            assert held < c.min_hold_ticks or risk >= release  # stays: hold or risk still high
        else:
            assert held >= c.min_hold_ticks and risk < release  # releases only when both hold
        held = held + 1 if now else 0
        previous = now
    finished, _ = runs(flags)
    assert all(length >= c.min_hold_ticks for length in finished)  # no chatter
    assert shield.ticks == len(sequence) and shield.interventions == sum(flags)
    assert shield.engagements == len(finished) + (1 if flags[-1] else 0)
    assert shield.intervention_rate == pytest.approx(sum(flags) / len(flags))


@settings(max_examples=100, deadline=None)
@given(shields(), risks)
def test_exact_pass_through_below_the_threshold(shield, sequence):
    below = [min(r, np.nextafter(shield.config.threshold, 0)) for r in sequence]
    assert not any(shield.update(r) for r in below)
    assert shield.interventions == 0 and shield.engagements == 0 and not shield.engaged


@settings(max_examples=100, deadline=None)
@given(shields(), risks, risks)
def test_reset_starts_a_fresh_episode_and_counters_accumulate(shield, first, second):
    twin = RiskShield(config=shield.config)
    for r in first:
        shield.update(r)
    shield.reset()
    assert not shield.engaged
    got = [shield.update(r) for r in second]
    assert got == [twin.update(r) for r in second]
    assert shield.ticks == len(first) + len(second)
    shield.reset_counters()
    assert (shield.ticks, shield.interventions, shield.intervention_rate) == (0, 0, 0.0)


def test_hold_and_hysteresis_by_hand():
    shield = RiskShield(threshold=0.6, release=0.4, min_hold_ticks=3)
    sequence = [0.1, 0.6, 0.1, 0.1, 0.1, 0.5, 0.7, 0.5, 0.45, 0.39, 0.59]
    expected = [False, True, True, True, False, False, True, True, True, False, False]
    assert [shield.update(r) for r in sequence] == expected
    assert shield.engagements == 2 and shield.interventions == 6


def test_default_release_and_config():
    assert default_release(0.5) == pytest.approx(0.4)
    assert default_release(0.1) == pytest.approx(0.05)
    config = ShieldConfig(threshold=0.7)
    assert config.release_below == pytest.approx(0.6) and config.min_hold_ticks == 10
    assert ShieldConfig.from_dict(config.to_dict()) == config
    assert "release=0.6" in repr(RiskShield(config=config))


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (
            {"threshold": 1.5},
            ValueError,
            r"ShieldConfig.threshold: expected a number >= 0.0 and <= 1.0, got 1.5",
        ),
        ({"threshold": 0.0}, ValueError, r"ShieldConfig.threshold: expected a number > 0.0"),
        ({"threshold": 0.5, "release": 0.6}, ValueError, r"release: expected a number <= thresh"),
        ({"min_hold_ticks": 0}, ValueError, r"ShieldConfig.min_hold_ticks: expected an int >= 1"),
        ({"min_hold_ticks": 2.0}, TypeError, r"ShieldConfig.min_hold_ticks: expected an int"),
    ],
)
def test_bad_config(kwargs, error, message):
    with pytest.raises(error, match=message):
        RiskShield(**kwargs)


def test_unknown_config_key_and_bad_risk():
    with pytest.raises(ValueError, match="hold"):
        ShieldConfig.from_dict({"threshold": 0.5, "hold": 3})
    with pytest.raises(TypeError, match="config must be a ShieldConfig"):
        RiskShield(config={"threshold": 0.5})
    shield = RiskShield()
    for bad, error in [(float("nan"), ValueError), (1.2, ValueError), ("x", TypeError)]:
        with pytest.raises(error, match="risk must be"):
            shield.update(bad)
    with pytest.raises(TypeError, match="got a bool"):
        shield.update(True)
    assert shield.ticks == 0
