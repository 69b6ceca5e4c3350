"""The oracle risk: causal (current state only), in [0, 1], high for a stalled car ahead."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.sim import make_env
from vlaad_plugin.sim.oracle import (
    OracleConfig,
    OracleToken,
    oracle_pairs,
    oracle_risk,
    time_to_collision,
)

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

FAST = {"control_hz": 4, "simulation_hz": 8, "frame_hz": 4}
CRUISE = np.array([0.0, 0.0], np.float32)


def _env(scenario: str = "highway", seed: int = 0):
    env = make_env(scenario, seed=seed, frame_size=64, observation="none", **FAST)
    env.reset(seed=seed)
    return env


def _empty_road(env, speed: float = 20.0):
    u = env.unwrapped
    ego = u.vehicle
    u.road.vehicles = [ego]
    u.road.objects = []
    ego.speed = speed
    return u, ego


def _ahead(ego, metres: float, lateral: float = 0.0) -> np.ndarray:
    lane = ego.lane
    s, _ = lane.local_coordinates(ego.position)
    return lane.position(s + metres, lateral)


def test_empty_road_is_zero_and_infinite_ttc():
    env = _env()
    _empty_road(env)
    assert time_to_collision(env) == math.inf
    assert oracle_risk(env) == 0.0
    env.close()


@pytest.mark.parametrize("kind", ["vehicle", "obstacle"])
def test_stalled_car_right_ahead_in_lane_is_high(kind):
    env = _env()
    u, ego = _empty_road(env, speed=20.0)
    pos = _ahead(ego, 15.0)
    if kind == "vehicle":
        other = Vehicle(u.road, pos, heading=ego.heading, speed=0.0)
    else:
        other = Obstacle(u.road, pos, ego.heading)
        other.LENGTH, other.WIDTH = 4.5, 2.0
    (u.road.vehicles if kind == "vehicle" else u.road.objects).append(other)
    gap = 15.0 - ego.LENGTH / 2 - other.LENGTH / 2
    assert time_to_collision(env) == pytest.approx(gap / 20.0, abs=1e-6)
    assert oracle_risk(env) == pytest.approx(1.0 - gap / 20.0 / 3.0, abs=1e-6)
    assert oracle_risk(env) > 0.7
    env.close()


def test_car_in_the_next_lane_and_car_pulling_away_are_zero():
    env = _env()
    u, ego = _empty_road(env, speed=20.0)
    # Stalled in the neighbouring lane (4 m to the side): passes by.
    u.road.vehicles.append(Vehicle(u.road, _ahead(ego, 15.0, 4.0), ego.heading, speed=0.0))
    # Same lane, ahead, faster than the ego: never reached.
    u.road.vehicles.append(Vehicle(u.road, _ahead(ego, 12.0), ego.heading, speed=25.0))
    assert oracle_risk(env) == 0.0
    env.close()


def test_overlap_now_is_one_and_horizon_sets_the_scale():
    env = _env()
    u, ego = _empty_road(env, speed=10.0)
    u.road.vehicles.append(Vehicle(u.road, _ahead(ego, 3.0), ego.heading, speed=10.0))
    assert oracle_risk(env) == 1.0
    u.road.vehicles[-1].position = _ahead(ego, 25.0)
    u.road.vehicles[-1].speed = 0.0
    ttc = (25.0 - 5.0) / 10.0  # 2 s
    assert oracle_risk(env, OracleConfig(horizon_s=3.0)) == pytest.approx(1 - ttc / 3.0)
    assert oracle_risk(env, OracleConfig(horizon_s=1.5)) == 0.0
    env.close()


def test_pedestrian_crossing_in_front():
    env = _env("intersection", seed=1)
    u, ego = _empty_road(env, speed=10.0)
    from vlaad_plugin.sim import Pedestrian

    side = _ahead(ego, 20.0, -6.0)
    direction = _ahead(ego, 20.0, 6.0) - side
    ped = Pedestrian(u.road, side, direction, span=12.0, walk_speed=3.0, wait_s=0.0)
    ped.speed = 3.0  # walking now (its step sets the speed)
    u.road.objects.append(ped)
    assert 0.0 < oracle_risk(env, OracleConfig(horizon_s=3.0)) < 1.0
    env.close()


@settings(max_examples=8, deadline=None)
@given(
    scenario=st.sampled_from(["highway", "highway-blocked", "merge", "intersection"]),
    seed=st.integers(0, 50),
    ticks=st.integers(0, 6),
    ahead=st.integers(1, 8),
    accel=st.floats(-1.0, 1.0),
)
def test_causal_current_state_only(scenario, seed, ticks, ahead, accel):
    """The oracle at tick t equals the oracle of a deep copy at t, and stepping a copy forward
    (the future) does not change the value at t; range [0, 1]."""
    env = _env(scenario, seed)
    action = np.array([accel, 0.0], np.float32)
    for _ in range(ticks):
        env.step(action)
    value = oracle_risk(env)
    assert 0.0 <= value <= 1.0
    twin = copy.deepcopy(env.unwrapped)
    assert oracle_risk(twin) == value
    future = copy.deepcopy(env.unwrapped)
    for _ in range(ahead):
        future.step(action)
    assert oracle_risk(env) == value  # the original, after its future was simulated
    assert oracle_risk(copy.deepcopy(env.unwrapped)) == value
    env.close()


def test_token_surface():
    env = _env()
    token = OracleToken()
    with pytest.raises(RuntimeError, match="no env bound"):
        token.step(None)
    token.bind(env)
    token.reset()
    assert token.ready
    risks = []
    for _ in range(4):
        risks.append(token.step(np.zeros((8, 8, 3), np.uint8)))
        assert risks[-1] == oracle_risk(env)
        env.step(CRUISE)
    assert token.stats == {"ticks": 4}
    assert all(0.0 <= r <= 1.0 for r in risks)
    with pytest.raises(ValueError, match="horizon_s"):
        OracleConfig(horizon_s=0.0)
    with pytest.raises(ValueError, match="unknown"):
        OracleConfig.from_dict({"horizon": 3.0})
    env.close()


LOOKAHEAD = OracleConfig(model="lookahead")


def test_lookahead_matches_constant_velocity_on_a_stalled_car_within_one_substep():
    """Ego holding zero controls toward a stalled car: both models predict the same contact,
    the lookahead at the first physics sub-step at which highway-env has crashed the ego."""
    env = _env()
    u, ego = _empty_road(env, speed=20.0)
    other = Vehicle(u.road, _ahead(ego, 30.0), heading=ego.heading, speed=0.0)
    u.road.vehicles.append(other)
    ego.action = {"steering": 0.0, "acceleration": 0.0}
    dt = 1.0 / u.config["simulation_frequency"]
    cv, la = time_to_collision(env), time_to_collision(env, LOOKAHEAD)
    assert math.isfinite(cv) and abs(la - cv) <= dt + 1e-9
    assert round(la / dt, 6).is_integer()  # a whole number of sub-steps
    # Actors beyond radius_m are not in the copy: the stalled car 30 m ahead is then unseen.
    assert time_to_collision(env, OracleConfig(model="lookahead", radius_m=20.0)) == math.inf
    # Braking hard now (the held control) stops short of it.
    ego.action = {"steering": 0.0, "acceleration": -20.0}
    assert time_to_collision(env, LOOKAHEAD) == math.inf
    env.close()


def test_lookahead_sees_a_leader_braking_that_constant_velocity_misses():
    """An IDM leader at the ego's speed brakes for a stalled car: constant velocity (everybody
    keeps going) predicts nothing within 3 s; the lookahead, with the ego holding its speed,
    predicts the rear-end contact. A car passing by in the next lane is zero under both."""
    from highway_env.vehicle.behavior import IDMVehicle

    env = _env()
    u, ego = _empty_road(env, speed=20.0)
    ego.action = {"steering": 0.0, "acceleration": 0.0}
    leader = IDMVehicle(u.road, _ahead(ego, 20.0), ego.heading, speed=20.0, target_speed=20.0)
    leader.enable_lane_change = False
    stalled = Vehicle(u.road, _ahead(ego, 70.0), heading=ego.heading, speed=0.0)
    u.road.vehicles += [leader, stalled]
    assert time_to_collision(env) == math.inf
    ttc = time_to_collision(env, LOOKAHEAD)
    assert 0.5 < ttc < 3.0
    u.road.vehicles = [ego, Vehicle(u.road, _ahead(ego, 15.0, 4.0), ego.heading, speed=25.0)]
    assert oracle_risk(env, LOOKAHEAD) == oracle_risk(env) == 0.0
    env.close()


def test_lookahead_already_crashed_is_one():
    env = _env()
    _, ego = _empty_road(env)
    ego.crashed = True
    assert oracle_risk(env, LOOKAHEAD) == 1.0
    env.close()


STATES = {
    "scenario": st.sampled_from(
        ["highway", "highway-blocked", "merge", "roundabout", "intersection"]
    ),
    "seed": st.integers(0, 50),
    "ticks": st.integers(0, 5),
}
"""A scenario driven a few ticks from a seed: the states the lookahead properties start from."""


@settings(max_examples=6, deadline=None)
@given(
    **STATES,
    accel=st.floats(-1.0, 1.0),
    steer=st.floats(-0.2, 0.2),
)
def test_lookahead_reads_the_state_and_leaves_the_env_untouched(
    scenario, seed, ticks, accel, steer
):
    """The lookahead steps a copy of the road only: the env, its random generators and its
    future are bit for bit those of a twin that never asked; a deep copy gives the same value."""
    env, twin = _env(scenario, seed), _env(scenario, seed)
    action = np.array([accel, steer], np.float32)
    for _ in range(ticks):
        env.step(action)
        twin.step(action)
    value = time_to_collision(env, LOOKAHEAD)
    assert value == math.inf or 0.0 <= value <= LOOKAHEAD.horizon_s
    assert time_to_collision(copy.deepcopy(env.unwrapped), LOOKAHEAD) == value
    assert time_to_collision(env, LOOKAHEAD) == value  # asking again: the same
    assert (
        env.unwrapped.np_random.bit_generator.state == twin.unwrapped.np_random.bit_generator.state
    )
    for _ in range(3):
        env.step(action)
        twin.step(action)
    for a, b in zip(env.unwrapped.road.vehicles, twin.unwrapped.road.vehicles, strict=True):
        assert np.array_equal(a.position, b.position) and a.speed == b.speed
    env.close()
    twin.close()


TAKEOVER = OracleConfig(model="takeover")


def _brake(view):
    """A takeover driver: full brake, wheels straight (the env's continuous action)."""
    assert view.vehicle is view.controlled_vehicles[0] and view.vehicle in view.road.vehicles
    return np.array([-1.0, 0.0])


@settings(max_examples=10, deadline=None)
@given(
    gap=st.floats(15.0, 80.0),
    speed=st.floats(8.0, 30.0),
    delays=st.tuples(*[st.integers(0, 8)] * 2),
)
def test_takeover_is_the_braking_distance_after_the_delay(gap, speed, delays):
    """Ego holding its speed towards a stalled car, a braking driver taking over after ``k``
    control ticks: a contact within the horizon exactly when the distance driven in the delay
    plus the braking distance exceeds the gap and the braking car reaches it in time (up to one
    control tick of discretisation); a later takeover is never safer; the hold decides the gate."""
    env = _env()
    u, ego = _empty_road(env, speed=speed)
    u.road.vehicles.append(Vehicle(u.road, _ahead(ego, gap), heading=ego.heading, speed=0.0))
    ego.action = {"steering": 0.0, "acceleration": 0.0}
    dt = 1.0 / u.config["policy_frequency"]
    free = gap - float(ego.LENGTH)  # bumper to bumper
    ttc = {
        k: time_to_collision(env, OracleConfig(model="takeover", takeover_ticks=k), driver=_brake)
        for k in sorted(delays)
    }
    hold = time_to_collision(env, LOOKAHEAD)
    for k, value in ttc.items():
        if math.isinf(hold):  # the gate: holding on is safe, the driver is never asked
            assert math.isinf(value)
            continue
        delay = k * dt
        need = speed * delay + speed**2 / (2 * 5.0)  # 5 m/s^2 at |action| = 1
        if need < free - speed * dt:
            assert math.isinf(value), (k, need, free)
        elif need > free + speed * dt:  # contact: while holding, or braking after the delay
            rest = free - speed * delay
            brake = (speed - math.sqrt(max(speed**2 - 10.0 * rest, 0.0))) / 5.0
            contact = hold if delay >= hold else delay + brake
            if contact < TAKEOVER.horizon_s - dt:
                assert math.isfinite(value) and value >= hold - 1e-9, (k, need, free)
            elif contact > TAKEOVER.horizon_s + dt:
                assert math.isinf(value), (k, contact)
    a, b = sorted(delays)
    assert oracle_risk(env, OracleConfig(model="takeover", takeover_ticks=a), driver=_brake) <= (
        oracle_risk(env, OracleConfig(model="takeover", takeover_ticks=b), driver=_brake)
    )
    env.close()


def test_takeover_needs_a_driver_and_is_never_asked_when_holding_on_is_safe():
    env = _env()
    _empty_road(env)

    def refuse(view):
        raise AssertionError("the driver must not be asked: nothing ahead")

    assert time_to_collision(env, TAKEOVER, driver=refuse) == math.inf
    with pytest.raises(ValueError, match="needs a driver"):
        time_to_collision(env, TAKEOVER)
    with pytest.raises(ValueError, match="needs a driver"):
        oracle_risk(env, LOOKAHEAD, driver=_brake)
    with pytest.raises(ValueError, match="takeover_ticks"):
        OracleConfig(model="takeover", takeover_ticks=-1)
    assert oracle_pairs("model:takeover,takeover_ticks:10") == (
        ("model", "takeover"),
        ("takeover_ticks", 10),
    )
    with pytest.raises(ValueError, match="takeover_ticks"):
        oracle_pairs("takeover_ticks:soon")
    with pytest.raises(ValueError, match="takeover model"):
        OracleConfig(model="takeover", margin_m=1.0)
    token = OracleToken(TAKEOVER, driver=_brake).bind(env)
    assert token.step() == 0.0 and token.driver is _brake
    env.close()


@settings(max_examples=5, deadline=None)
@given(**STATES, accel=st.floats(0.0, 1.0))
def test_takeover_by_the_expert_leaves_the_env_and_the_expert_untouched(
    scenario, seed, ticks, accel
):
    """The takeover drives the privileged expert on the copy only: the env, its random
    generators, its future and the expert's own state on the real ego are those of a twin that
    never asked, and asking again gives the same value."""
    from vlaad_plugin.policies.expert import PrivilegedExpert

    expert = PrivilegedExpert(check_every=1)
    env, twin = _env(scenario, seed), _env(scenario, seed)
    action = np.array([accel, 0.0], np.float32)
    for _ in range(ticks):
        for e in (env, twin):
            e.step(expert.act(e) if accel > 0.9 else action)  # the expert's state on both egos
    value = time_to_collision(env, TAKEOVER, driver=expert.act)
    assert value == math.inf or 0.0 <= value <= TAKEOVER.horizon_s
    assert time_to_collision(env, TAKEOVER, driver=expert.act) == value
    mine, theirs = env.unwrapped.vehicle, twin.unwrapped.vehicle
    slots, twins = getattr(mine, "vlaad_expert", {}), getattr(theirs, "vlaad_expert", {})
    assert slots.keys() == twins.keys()
    for key, state in slots.items():  # the expert's speed cap, tick and shadow driver
        other = twins[key]
        assert (state["cap"], state["tick"]) == (other["cap"], other["tick"])
        assert np.array_equal(state["shadow"].position, other["shadow"].position)
    assert (
        env.unwrapped.np_random.bit_generator.state == twin.unwrapped.np_random.bit_generator.state
    )
    for _ in range(3):
        for e in (env, twin):
            e.step(expert.act(e))
    for a, b in zip(env.unwrapped.road.vehicles, twin.unwrapped.road.vehicles, strict=True):
        assert np.array_equal(a.position, b.position) and a.speed == b.speed
    env.close()
    twin.close()


def test_token_period_holds_the_risk_between_recomputations():
    env = _env()
    u, ego = _empty_road(env, speed=20.0)
    u.road.vehicles.append(Vehicle(u.road, _ahead(ego, 40.0), heading=ego.heading, speed=0.0))
    token = OracleToken(OracleConfig(period_ticks=3)).bind(env)
    token.reset()
    got, fresh = [], []
    for _ in range(7):
        got.append(token.step())
        fresh.append(oracle_risk(env))
        env.step(CRUISE)
    assert got == [fresh[0]] * 3 + [fresh[3]] * 3 + [fresh[6]]
    assert fresh[0] < fresh[3] < fresh[6]  # closing in: holding is visible
    token.reset()  # a new episode recomputes on its first tick
    assert token.step() == oracle_risk(env)
    assert "period_ticks=3" in repr(token)
    env.close()


def test_oracle_config_and_spec_errors():
    with pytest.raises(ValueError, match="model"):
        OracleConfig(model="ballistic")
    with pytest.raises(ValueError, match="margin"):
        OracleConfig(model="lookahead", margin_m=0.5)
    with pytest.raises(ValueError, match="period_ticks"):
        OracleConfig(period_ticks=0)
    assert oracle_pairs("model:lookahead,radius_m:60,period_ticks:5") == (
        ("model", "lookahead"),
        ("radius_m", 60.0),
        ("period_ticks", 5),
    )
    for bad, match in (
        ("speed:3", "KEY one of"),
        ("model", "KEY one of"),
        ("period_ticks:x", "period_ticks"),
        ("model:x", "model"),
    ):
        with pytest.raises(ValueError, match=match):
            oracle_pairs(bad)
