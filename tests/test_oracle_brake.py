"""The brake oracle: a safety filter's question of the agent's proposed action, exact for its model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle
from hypothesis import event, given, settings
from hypothesis import strategies as st

from vlaad_plugin.adapters.shield import ShieldedAgent
from vlaad_plugin.shield import ShieldConfig
from vlaad_plugin.sim import make_env
from vlaad_plugin.sim.env import past_lane_edge
from vlaad_plugin.sim.oracle import OracleConfig, OracleToken, oracle_pairs, time_to_collision

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

BRAKE = OracleConfig(model="brake", horizon_s=6.0, proposal=True, takeover_ticks=1)
CONTROL_HZ, SIM_HZ = 4, 20  # one control tick = 5 sub-steps of 0.05 s
DECEL = 5.0  # m/s^2: the env's acceleration range is [-5, 5]


def _road(speed: float, *others: tuple[float, float, float, float]):
    """A highway with the ego alone at ``speed``, plus ``(ahead_m, lateral_m, heading, speed)``
    vehicles placed on its lane's frame."""
    env = make_env(
        "highway",
        seed=0,
        frame_size=64,
        observation="none",
        control_hz=CONTROL_HZ,
        simulation_hz=SIM_HZ,
        frame_hz=CONTROL_HZ,
    )
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    u.road.vehicles[:] = [ego]
    u.road.objects[:] = []
    ego.speed = speed
    lane = ego.lane
    s, _ = lane.local_coordinates(ego.position)
    ego.position = lane.position(s, 0.0)
    ego.heading = lane.heading_at(s)
    for ahead, lateral, heading, v in others:
        at = lane.position(s + ahead, lateral)
        u.road.vehicles.append(Vehicle(u.road, at, heading=ego.heading + heading, speed=v))
    return env


@settings(max_examples=25, deadline=None)
@given(
    gap=st.floats(12.0, 90.0),
    speed=st.floats(5.0, 20.0),
    accel=st.floats(0.0, 0.5),
    ticks=st.tuples(st.integers(0, 4), st.integers(0, 4)),
)
def test_a_stalled_car_is_hit_exactly_when_the_stopping_distance_exceeds_the_gap(
    gap, speed, accel, ticks
):
    """Ego straight towards a stalled car, its proposal held ``k`` control ticks and then full
    braking: a contact exactly when the distance to a standstill exceeds the free gap (up to one
    sub-step of discretisation); a later brake and a harder push are never safer."""
    env = _road(speed, (gap, 0.0, 0.0, 0.0))
    proposal = np.array([accel, 0.0])
    free = gap - 5.0  # bumper to bumper: both cars are 5 m long
    dt = 1.0 / SIM_HZ
    values = {}
    for k in sorted(ticks):
        config = OracleConfig(model="brake", horizon_s=6.0, proposal=True, takeover_ticks=k)
        values[k] = time_to_collision(env, config, proposal=proposal)
        hold = k / CONTROL_HZ
        v1 = speed + DECEL * accel * hold
        need = speed * hold + DECEL * accel * hold**2 / 2 + v1**2 / (2 * DECEL)
        slack = v1 * dt + DECEL * dt  # one sub-step of Euler
        if need < free - slack:
            assert math.isinf(values[k]), (k, need, free)
        elif need > free + slack:
            assert math.isfinite(values[k]), (k, need, free)
    a, b = sorted(ticks)
    assert values[a] >= values[b]  # braking later is never safer
    harder = time_to_collision(
        env,
        OracleConfig(model="brake", horizon_s=6.0, proposal=True, takeover_ticks=b),
        proposal=np.array([min(accel + 0.3, 1.0), 0.0]),
    )
    assert harder <= values[b]
    env.close()


def test_followers_are_left_to_their_own_driver_and_crossing_traffic_is_not():
    """A faster car right behind would rear-end a braking ego at constant velocity; it is a
    follower, so it is ignored. The same car crossing the ego's path is not."""
    behind = _road(10.0, (-15.0, 0.0, 0.0, 30.0))
    assert time_to_collision(behind, BRAKE, proposal=np.array([-1.0, 0.0])) == math.inf
    assert math.isfinite(time_to_collision(behind, OracleConfig(horizon_s=6.0)))  # cv counts it
    crossing = _road(10.0, (12.0, 20.0, -math.pi / 2, 10.0))  # from the right, across its lane
    assert math.isfinite(time_to_collision(crossing, BRAKE, proposal=np.array([0.0, 0.0])))
    for env in (behind, crossing):
        env.close()


def test_the_roadside_counts_and_the_proposal_decides():
    """An empty straight road: holding the lane is safe; steering hard, the braking car still
    leaves the road. The state is only read: asking twice gives the same answer."""
    env = _road(20.0)
    assert time_to_collision(env, BRAKE, proposal=np.array([0.0, 0.0])) == math.inf
    hard = time_to_collision(env, BRAKE, proposal=np.array([0.0, 0.6]))
    assert math.isfinite(hard) and hard == time_to_collision(
        env, BRAKE, proposal=np.array([0.0, 0.6])
    )
    env.close()


def test_proposals_are_required_refused_and_parsed():
    env = _road(10.0, (30.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="proposed action"):
        time_to_collision(env, BRAKE)
    with pytest.raises(ValueError, match="proposed action"):
        time_to_collision(env, OracleConfig(model="brake"), proposal=np.zeros(2))
    with pytest.raises(ValueError, match=r"\(2,\)"):
        time_to_collision(env, BRAKE, proposal=np.zeros(3))
    with pytest.raises(ValueError, match=r"\(2,\)"):
        time_to_collision(env, BRAKE, proposal=np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="constant_velocity model ignores"):
        OracleConfig(proposal=True)
    with pytest.raises(TypeError, match="proposal"):
        OracleConfig(model="brake", proposal=1)
    assert oracle_pairs("model:brake,proposal:true,horizon_s:6") == (
        ("model", "brake"),
        ("proposal", True),
        ("horizon_s", 6.0),
    )
    with pytest.raises(ValueError, match="true or false"):
        oracle_pairs("model:brake,proposal:maybe")
    # Without a proposal the brake model reads the controls the ego applied last.
    near = _road(10.0, (18.0, 0.0, 0.0, 0.0))  # 13 m free: 12.5 m to stop at 0, 15.5 at +5 m/s^2
    applied = OracleConfig(model="brake", horizon_s=6.0)
    near.unwrapped.vehicle.action = {"acceleration": 0.0, "steering": 0.0}
    assert time_to_collision(near, applied) == math.inf
    near.unwrapped.vehicle.action = {"acceleration": 5.0, "steering": 0.0}
    assert math.isfinite(time_to_collision(near, applied))
    token = OracleToken(BRAKE).bind(near)
    assert token.wants_proposal and not OracleToken().wants_proposal
    with pytest.raises(RuntimeError, match="propose"):
        token.step()
    token.propose(np.array([1.0, 0.0]))
    assert token.step() > 0.0
    with pytest.raises(RuntimeError, match="propose"):  # each proposal serves one step
        token.step()
    token.propose(np.array([0.0, 0.0]))
    assert token.step() == 0.0
    near.close()
    env.close()


class _Recorder:
    """A risk source that records what it was proposed and when it was stepped."""

    def __init__(self):
        self.log = []

    def reset(self, *args, **kwargs):
        self.log.clear()

    def propose(self, action):
        self.log.append(("propose", action))

    def step(self, frames=None):
        self.log.append(("step", None))
        return 0.0


def test_the_shield_proposes_the_agents_own_action_before_it_decides():
    source = _Recorder()
    mine = np.array([0.3, -0.1], np.float32)
    agent = ShieldedAgent(lambda env, frame: mine, source, ShieldConfig(threshold=0.5))
    agent.reset()
    out = agent.act(None, None)
    assert out is mine  # below the threshold: the agent's own action object
    assert [kind for kind, _ in source.log] == ["propose", "step"] and source.log[0][1] is mine


def test_others_along_their_routes_stay_in_their_lanes():
    """A car beside the ego heading towards its lane: at constant velocity it cuts in within
    half a second; along its planned route (its lane, at constant speed) it never does."""
    from highway_env.vehicle.behavior import IDMVehicle

    env = _road(15.0)
    u = env.unwrapped
    ego = u.vehicle
    lane = ego.lane
    s, _ = lane.local_coordinates(ego.position)
    beside = IDMVehicle(u.road, lane.position(s + 3.0, -4.0), heading=ego.heading + 0.3, speed=15.0)
    u.road.vehicles.append(beside)
    hold = np.zeros(2)
    cv = time_to_collision(env, BRAKE, proposal=hold)
    assert 0.0 < cv < 0.6
    route = OracleConfig(model="brake", horizon_s=6.0, proposal=True, actors="route")
    assert time_to_collision(env, route, proposal=hold) == math.inf
    # A stalled car dead ahead is as close either way (nothing to follow: constant velocity).
    near = _road(10.0, (18.0, 0.0, 0.0, 0.0))
    push = np.array([1.0, 0.0])
    assert time_to_collision(near, route, proposal=push) == time_to_collision(
        near, BRAKE, proposal=push
    )
    with pytest.raises(ValueError, match="only the brake model"):
        OracleConfig(model="lookahead", actors="route")
    with pytest.raises(ValueError, match="actors"):
        OracleConfig(model="brake", actors="psychic")
    assert oracle_pairs("model:brake,actors:route") == (("model", "brake"), ("actors", "route"))
    for e in (env, near):
        e.close()


def _placed(scenario, rates, where, turn, speed):
    """An empty road of ``scenario`` at ``rates`` (control, simulation Hz), the ego alone on it
    at ``where = (lane pick, fraction along, lateral m)`` of one of its lanes, turned ``turn``
    rad from the lane's heading, at ``speed``."""
    control_hz, sim_hz = rates
    env = make_env(
        scenario,
        seed=0,
        frame_size=64,
        observation="none",
        control_hz=control_hz,
        simulation_hz=sim_hz,
        frame_hz=control_hz,
        duration_s=60.0,
    )
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    lanes = [lane for ends in u.road.network.graph.values() for ls in ends.values() for lane in ls]
    pick, along, lateral = where
    lane = lanes[pick % len(lanes)]
    s = along * lane.length
    ego.position = lane.position(s, lateral)
    ego.heading = lane.heading_at(s) + turn
    ego.speed = speed
    ego.on_state_update()
    u.road.vehicles[:] = [ego]
    u.road.objects[:] = []
    return env


@settings(max_examples=30, deadline=None)
@given(
    scenario=st.sampled_from(["merge", "roundabout", "intersection", "highway"]),
    rates=st.sampled_from([(20, 20), (CONTROL_HZ, SIM_HZ)]),
    where=st.tuples(st.integers(0, 10**6), st.floats(0.0, 1.0), st.floats(-6.0, 6.0)),
    turn=st.floats(-0.6, 0.6),
    speed=st.floats(3.0, 20.0),
    proposal=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.2, 0.2)),
    takeover=st.integers(0, 40),
)
def test_the_closest_lane_roadside_is_the_envs_own_check_to_the_tick(
    scenario, rates, where, turn, speed, proposal, takeover
):
    """``roadside="closest"``: the ego placed anywhere near any lane of an empty road, its
    proposal held for ``takeover`` control ticks and then full braking, steering held. The
    oracle's first roadside contact is the tick at which the env itself, stepped with those
    actions, ends the episode at the roadside (or neither does before the car stands)."""
    control_hz, sim_hz = rates
    env = _placed(scenario, (control_hz, sim_hz), where, turn, speed)
    u = env.unwrapped
    ego = u.vehicle
    act = np.array(proposal, np.float32)
    config = OracleConfig(
        model="brake", horizon_s=6.0, proposal=True, takeover_ticks=takeover, roadside="closest"
    )
    ttc = time_to_collision(env, config, proposal=act)
    if ego.lane is not None and past_lane_edge(ego.lane, ego.position) is not None:
        assert ttc == 0.0  # already beyond the roadside
        event("starts beyond the roadside")
        env.close()
        return
    brake = np.array([-1.0, act[1]], np.float32)
    hit = None
    for tick in range(1, 6 * control_hz + 1):
        moving = ego.speed > 0.0
        u.road.vehicles[:] = [ego]  # nobody spawned on the way
        _, _, terminated, truncated, info = env.step(act if tick <= takeover else brake)
        if any(i["type"] == "offroad" for i in info["infractions"]):
            hit = tick
            break
        if terminated or truncated or not moving or ego.speed <= 0.0:
            break  # the env's episode is over, or the car stands: nothing more to compare
    event("the env hits the roadside" if hit else "no roadside before the episode ends")
    if hit is None:
        assert ttc > (tick - 1) / control_hz, (ttc, tick)
    else:
        assert round(ttc * control_hz) == hit and abs(ttc * control_hz - hit) < 1e-6, (ttc, hit)
    env.close()


def test_the_roadside_lanes_and_the_brake_steering_are_validated_and_parsed():
    assert oracle_pairs("model:brake,roadside:closest") == (
        ("model", "brake"),
        ("roadside", "closest"),
    )
    with pytest.raises(ValueError, match="only the brake model reads lanes"):
        OracleConfig(model="lookahead", roadside="closest")
    with pytest.raises(ValueError, match="roadside"):
        OracleConfig(model="brake", roadside="nearest")
    assert oracle_pairs("model:brake,brake_steering:lane") == (
        ("model", "brake"),
        ("brake_steering", "lane"),
    )
    with pytest.raises(ValueError, match="only the brake model brakes"):
        OracleConfig(model="takeover", brake_steering="lane")
    with pytest.raises(ValueError, match="brake_steering"):
        OracleConfig(model="brake", brake_steering="steer")


def _closest(takeover, **fields):
    """The brake filter with the env's roadside rule, the proposal held ``takeover`` ticks."""
    return OracleConfig(
        model="brake",
        horizon_s=6.0,
        proposal=True,
        takeover_ticks=takeover,
        roadside="closest",
        **fields,
    )


def _stepped_in_lane(u, act, takeover, acceleration):
    """The sub-step at which the env's ego, copied and stepped by highway-env (`Vehicle.step`),
    is first past the roadside by the env's rule (checked every control tick), None if not
    within 6 s: ``act`` for ``takeover`` control ticks, then ``acceleration`` (the speed
    floored at 0) with highway-env's own lane keeping (`ControlledVehicle.steering_control`)."""
    from highway_env.vehicle.controller import ControlledVehicle

    ego = u.vehicle
    controls = dict(u.action_type.get_action(act.astype(np.float64)))
    low, high = u.action_type.steering_range
    car = Vehicle(u.road, ego.position.copy(), ego.heading, ego.speed)
    per_tick, dt = SIM_HZ // CONTROL_HZ, 1.0 / SIM_HZ
    for k in range(6 * SIM_HZ + 1):
        on_tick = k % per_tick == 0 and car.lane is not None
        if on_tick and past_lane_edge(car.lane, car.position) is not None:
            return k
        if k == 6 * SIM_HZ:
            return None
        if k < takeover * per_tick:
            car.action = dict(controls)
        else:
            if not isinstance(car, ControlledVehicle):
                car = ControlledVehicle(u.road, car.position.copy(), car.heading, car.speed)
            if car.speed != 0.0:
                car.follow_road()
            steer = float(np.clip(car.steering_control(car.target_lane_index), low, high))
            car.action = {"steering": steer, "acceleration": acceleration}
        Vehicle.step(car, dt)
        if k >= takeover * per_tick:
            car.speed = max(car.speed, 0.0)
    return None


@settings(max_examples=30, deadline=None)
@given(
    scenario=st.sampled_from(["merge", "roundabout", "intersection", "highway"]),
    where=st.tuples(st.integers(0, 10**6), st.floats(0.0, 1.0), st.floats(-2.0, 2.0)),
    turn=st.floats(-0.3, 0.3),
    speed=st.floats(3.0, 20.0),
    proposal=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
    takeover=st.integers(0, 8),
)
def test_braking_in_lane_is_highway_envs_own_lane_keeping(
    scenario, where, turn, speed, proposal, takeover
):
    """``brake_steering="lane"``: after the proposal's ``takeover`` control ticks the oracle's
    car brakes as a highway-env `ControlledVehicle` steering with its own lane keeping would,
    stepped by highway-env's `Vehicle.step`; its roadside contact (the env's rule) comes at the
    same tick, or neither has one."""
    env = _placed(scenario, (CONTROL_HZ, SIM_HZ), where, turn, speed)
    u = env.unwrapped
    act = np.array(proposal, np.float32)
    ttc = time_to_collision(env, _closest(takeover, brake_steering="lane"), proposal=act)
    hit = _stepped_in_lane(u, act, takeover, -DECEL)
    event("the roadside" if hit is not None else "no roadside")
    if hit is None:
        assert ttc == math.inf, ttc
    else:
        assert round(ttc * SIM_HZ) == hit, (ttc, hit)
    env.close()


@settings(max_examples=60, deadline=None)
@given(
    scenario=st.sampled_from(["merge", "roundabout", "intersection", "highway"]),
    where=st.tuples(st.integers(0, 10**6), st.floats(0.0, 1.0), st.floats(-4.0, 4.0)),
    turn=st.floats(-0.6, 0.6),
    speed=st.floats(3.0, 20.0),
    proposal=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
    takeover=st.integers(0, 8),
    steering=st.sampled_from(["hold", "lane"]),
)
def test_cruising_in_lane_is_the_later_way_out_by_highway_envs_own_lane_keeping(
    scenario, where, turn, speed, proposal, takeover, steering
):
    """``escape="brake_or_cruise"``: the contact is the later of the brake's and that of the
    same proposal followed by the speed held in lane, the car stepped by highway-env's
    `Vehicle.step` with its own lane keeping and the env's roadside rule (to the tick)."""
    env = _placed(scenario, (CONTROL_HZ, SIM_HZ), where, turn, speed)
    u = env.unwrapped
    act = np.array(proposal, np.float32)
    brake = _closest(takeover, brake_steering=steering)
    either = dataclasses.replace(brake, escape="brake_or_cruise")
    by_brake = time_to_collision(env, brake, proposal=act)
    ttc = time_to_collision(env, either, proposal=act)
    hit = _stepped_in_lane(u, act, takeover, 0.0)
    cruise = math.inf if hit is None else hit / SIM_HZ
    event(
        f"brake {'safe' if by_brake == math.inf else 'hits'}, cruise {'safe' if hit is None else 'hits'}"
    )
    if by_brake == math.inf:
        assert ttc == math.inf, ttc
    elif hit is None:
        assert ttc == math.inf, (ttc, by_brake)
    else:
        assert round(ttc * SIM_HZ) == round(max(by_brake, cruise) * SIM_HZ), (ttc, by_brake, hit)
    env.close()


def test_a_car_crossing_where_the_ego_would_stand_is_escaped_by_driving_on():
    """A car crossing the ego's lane just where full braking would leave the ego standing: the
    brake filter flags the proposal; with ``brake_or_cruise`` driving on at its speed clears
    the crossing, so the proposal is safe. A stalled car ahead that braking avoids stays safe,
    and one that neither escape avoids stays flagged, at the brake's (later) contact."""
    cross = (26.0, 25.0, -math.pi / 2, 10.0)  # ahead, left, heading across to the right, speed
    either = dataclasses.replace(BRAKE, escape="brake_or_cruise")
    coast = np.array([0.0, 0.0])
    env = _road(15.0, cross)
    assert math.isfinite(time_to_collision(env, BRAKE, proposal=coast))
    assert time_to_collision(env, either, proposal=coast) == math.inf
    env.close()
    env = _road(15.0, (60.0, 0.0, 0.0, 0.0))  # a stalled car 60 m ahead: braking stops short
    assert time_to_collision(env, BRAKE, proposal=coast) == math.inf
    assert time_to_collision(env, either, proposal=coast) == math.inf
    env.close()
    env = _road(15.0, (15.0, 0.0, 0.0, 0.0))  # 15 m ahead: braking and driving on both hit it
    by_brake = time_to_collision(env, BRAKE, proposal=coast)
    assert math.isfinite(by_brake)
    assert time_to_collision(env, either, proposal=coast) == by_brake
    env.close()
    with pytest.raises(ValueError, match="only the brake model tries ways out"):
        OracleConfig(model="lookahead", escape="brake_or_cruise")
    with pytest.raises(ValueError, match="escape"):
        OracleConfig(model="brake", escape="swerve")
    assert oracle_pairs("model:brake,escape:brake_or_cruise")[-1] == ("escape", "brake_or_cruise")
