"""The risk shield per stack: exact pass-through below the threshold, hysteresis / hold through
the wrappers, the override action of each stack, and a shielded closed-loop episode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin.adapters.shield import (
    SAFE_ACTIONS,
    ShieldAgentFactory,
    ShieldedAgent,
    ShieldedRisk,
    TraceAgentFactory,
    brake_action,
    expert_action,
    follow_action,
    lead_gap,
    make_shield,
    recover_action,
)
from vlaad_plugin.shield import RiskShield, ShieldConfig

CONFIG = ShieldConfig(threshold=0.6, release=0.4, min_hold_ticks=3)


class ListRisk:
    """A risk source replaying a list (a stand-in RiskToken)."""

    def __init__(self, values):
        self.values = list(values)
        self.k = 0

    def reset(self, *args, **kwargs):
        self.k = 0

    def step(self, frames=None):
        value = self.values[self.k]
        self.k += 1
        return value

    @property
    def stats(self):
        return {"ticks": self.k}


class RandomAgent:
    """Closed-loop agent with its own RNG: the same seed gives the same actions."""

    def __init__(self, seed):
        self.seed = seed

    def reset(self):
        self.rng = np.random.default_rng(self.seed)

    def act(self, env, frame):
        return self.rng.uniform(-1, 1, 2).astype(np.float32)


below = st.lists(st.floats(0.0, 0.5999, allow_nan=False), min_size=1, max_size=60)


@settings(max_examples=40, deadline=None)
@given(risks=below, seed=st.integers(0, 1000))
def test_agent_exact_pass_through_below_threshold(risks, seed):
    plain, shielded = RandomAgent(seed), ShieldedAgent(RandomAgent(seed), ListRisk(risks), CONFIG)
    plain.reset()
    shielded.reset()
    for _ in risks:
        a, b = plain.act(None, None), shielded.act(None, None)
        assert a.tobytes() == b.tobytes()
    assert shielded.episode["interventions"] == 0 and shielded.shield.interventions == 0


def test_agent_hold_hysteresis_and_brake():
    risks = [0.1, 0.7, 0.1, 0.1, 0.1, 0.5, 0.3, 0.65, 0.45, 0.45, 0.45, 0.2]
    # engage at 1; hold 3 ticks (1-3); release at 4 (0.1 < 0.4); 0.5 does not engage (< 0.6);
    # engage at 7, held 7-9, 0.45 >= release keeps it at 10, released at 11.
    expected = [False, True, True, True, False, False, False, True, True, True, True, False]
    agent = ShieldedAgent(RandomAgent(0), ListRisk(risks), CONFIG)
    plain = RandomAgent(0)
    agent.reset()
    plain.reset()
    for want in expected:
        got, ref = agent.act(None, None), plain.act(None, None)
        assert agent.shield.engaged == want
        if want:
            assert got[0] == -1.0 and got[1] == ref[1]  # brake, steering kept
        else:
            assert got.tobytes() == ref.tobytes()
    ep = agent.episode
    assert ep["interventions"] == sum(expected) == agent.shield.interventions
    assert ep["engagements"] == 2 and ep["intervals"] == [[1, 4], [7, 11]]
    assert agent.token.stats["ticks"] == len(risks)  # the source's own stats are kept
    agent.reset()
    assert agent.episode["interventions"] == 0 and agent.shield.interventions == sum(expected)


def test_brake_action_and_make_shield():
    a = np.array([0.3, -0.2], np.float32)
    b = brake_action(a)
    assert b.tolist() == pytest.approx([-1.0, -0.2]) and a[0] == np.float32(0.3)
    with pytest.raises(ValueError, match="acceleration"):
        brake_action(np.float32(1.0))
    shield = RiskShield(0.5)
    assert make_shield(shield) is shield
    with pytest.raises(TypeError, match="ShieldConfig"):
        make_shield({"threshold": 0.5})
    with pytest.raises(TypeError, match="risk source"):
        ShieldedRisk(object(), shield)


def test_factory_checks_its_source():
    with pytest.raises(ValueError, match="needs scorer_dir"):
        ShieldAgentFactory(agent=None, risk="token")
    with pytest.raises(ValueError, match="expected one of"):
        ShieldAgentFactory(agent=None, risk="lidar")
    with pytest.raises(ValueError, match="action: expected one of"):
        ShieldAgentFactory(agent=None, risk="oracle", action="swerve")
    factory = ShieldAgentFactory(agent=None, risk="oracle", oracle=(("horizon_s", 2.0),))
    assert factory.source().config.horizon_s == 2.0
    assert hash(factory) == hash(ShieldAgentFactory(None, "oracle", oracle=(("horizon_s", 2.0),)))

    class Checkpoint:
        policy_dir = "/ckpt"

    # cached_agent rebuilds an agent whose checkpoint directory was replaced: it reads policy_dir
    assert ShieldAgentFactory(Checkpoint(), "oracle").policy_dir == "/ckpt"
    assert TraceAgentFactory(Checkpoint()).policy_dir == "/ckpt" and factory.policy_dir is None
    for others in ((("oracle", "/s"),), (("a", "/s"), ("a", "/t"))):  # a name traced twice
        with pytest.raises(ValueError, match="unique names other than 'token' and 'oracle'"):
            TraceAgentFactory(Checkpoint(), "/s", others=others)
    lookahead = (("model", "lookahead"), ("period_ticks", 5))
    with pytest.raises(ValueError, match="unique names"):  # a scorer and an oracle share "a"
        TraceAgentFactory(Checkpoint(), others=(("a", "/s"),), oracles=(("a", lookahead),))

    class Plain:
        def build(self):
            return object()

    traced = TraceAgentFactory(Plain(), oracles=(("lookahead", lookahead),)).build()
    sources = traced.token.sources
    assert list(sources) == ["oracle", "lookahead"]
    assert sources["oracle"].config.model == "constant_velocity"
    assert (sources["lookahead"].config.model, sources["lookahead"].config.period_ticks) == (
        "lookahead",
        5,
    )


# ---- SB3 ------------------------------------------------------------------------------------
sb3_shield = pytest.importorskip("vlaad_plugin.adapters.sb3.shield")


class FakeModel:
    """SB3's predict surface: random actions of ``space`` for a batch of ``n``."""

    def __init__(self, space, seed=0):
        self.action_space = space
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        n = len(observation["risk"])
        if isinstance(self.action_space, spaces.Discrete):
            return self.rng.integers(0, self.action_space.n, n), state
        return self.rng.uniform(-1, 1, (n, *self.action_space.shape)).astype(np.float32), state


SPACES = [spaces.Discrete(5), spaces.Box(-1.0, 1.0, (2,), np.float32)]


@settings(max_examples=25, deadline=None)
@given(
    risks=st.lists(
        st.lists(st.floats(0.0, 0.5999, allow_nan=False), min_size=3, max_size=3),
        min_size=1,
        max_size=20,
    ),
    which=st.sampled_from([0, 1]),
)
def test_sb3_policy_exact_pass_through(risks, which):
    space = SPACES[which]
    plain, shielded = FakeModel(space), sb3_shield.ShieldedPolicy(FakeModel(space), CONFIG)
    for r in risks:
        obs = {"obs": np.zeros((3, 4)), "risk": np.array(r).reshape(3, 1)}
        a, _ = plain.predict(obs)
        b, _ = shielded.predict(obs)
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert shielded.interventions == 0


def test_sb3_policy_override_per_env_and_episode_start():
    model = sb3_shield.ShieldedPolicy(FakeModel(SPACES[0]), CONFIG)
    obs = {"obs": np.zeros((2, 4)), "risk": np.array([[0.9], [0.1]])}
    actions, _ = model.predict(obs)
    assert actions[0] == 4 and model.engaged.tolist() == [True, False]  # SLOWER of 5 actions
    obs["risk"] = np.array([[0.1], [0.1]])
    actions, _ = model.predict(obs)  # still held (min hold 3)
    assert actions[0] == 4
    actions, _ = model.predict(obs, episode_start=np.array([True, False]))  # env 0 restarts
    assert model.engaged.tolist() == [False, False]
    box = sb3_shield.ShieldedPolicy(FakeModel(SPACES[1]), CONFIG)
    actions, _ = box.predict({"risk": np.array([[0.95]])})
    assert actions[0, 0] == -1.0 and -1.0 <= actions[0, 1] <= 1.0  # full braking, steering kept


def test_slower_index_from_highway_env():
    import highway_env  # noqa: F401  (registers the envs)

    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    assert sb3_shield.slower_index(env) == env.unwrapped.action_type.actions_indexes["SLOWER"]
    env.close()
    assert sb3_shield.slower_index(n_actions=3) == 0
    with pytest.raises(ValueError, match="SLOWER"):
        sb3_shield.slower_index(n_actions=7)


class RiskEnv(gym.Env):
    """Dict(obs, risk) observations replaying a risk list; records the actions it receives."""

    def __init__(self, risks, discrete=True):
        self.risks = risks
        self.observation_space = spaces.Dict(
            {"obs": spaces.Box(-1, 1, (1,), np.float32), "risk": spaces.Box(0, 1, (1,), np.float32)}
        )
        self.action_space = spaces.Discrete(5) if discrete else SPACES[1]
        self.received = []

    def _obs(self):
        r = self.risks[min(self.k, len(self.risks) - 1)]
        return {"obs": np.zeros(1, np.float32), "risk": np.array([r], np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return self._obs(), {}

    def step(self, action):
        self.received.append(action)
        self.k += 1
        return self._obs(), 0.0, self.k >= len(self.risks), False, {}


def test_sb3_vec_env_overrides_causally_and_resets_on_done():
    from stable_baselines3.common.vec_env import DummyVecEnv

    risks = [0.1, 0.9, 0.1, 0.1, 0.1, 0.1]
    venv = sb3_shield.ShieldVecEnv(DummyVecEnv([lambda: RiskEnv(risks)]), CONFIG)
    venv.reset()
    flags = []
    for _ in range(len(risks)):
        _, _, dones, infos = venv.step(np.array([3]))
        flags.append(infos[0]["vlaad_shield"])
    # The action of step k is chosen on observation k (risk[k]): engaged on 1, held 1-3.
    assert flags == [False, True, True, True, False, False]
    received = venv.venv.envs[0].received
    assert [int(a) for a in received] == [3, 4, 4, 4, 3, 3]
    assert venv.episode_log == [{"env": 0, "ticks": 6, "interventions": 3}]
    assert venv.interventions == 3 and venv.intervention_rate == pytest.approx(0.5)


def test_sb3_vec_env_exact_pass_through_continuous():
    from stable_baselines3.common.vec_env import DummyVecEnv

    risks = [0.1, 0.5, 0.59, 0.0]
    venv = sb3_shield.ShieldVecEnv(DummyVecEnv([lambda: RiskEnv(risks, discrete=False)]), CONFIG)
    venv.reset()
    sent = np.random.default_rng(0).uniform(-1, 1, (len(risks), 1, 2)).astype(np.float32)
    for a in sent:
        venv.step(a)
    got = np.stack(venv.venv.envs[0].received)
    assert got.tobytes() == sent[:, 0].tobytes()


def test_sb3_vec_env_standstill_brake_stops_a_real_highway_car_without_reversing():
    import highway_env  # noqa: F401  (registers the envs)
    from stable_baselines3.common.vec_env import DummyVecEnv

    config = {
        "action": {"type": "ContinuousAction"},
        "vehicles_count": 0,
        "policy_frequency": 5,
        "duration": 100,
        "offroad_terminal": False,
    }

    def make():
        return gym.make("highway-v0", config=config)

    speeds = {}
    for standstill in (False, True):
        venv = sb3_shield.ShieldVecEnv(
            DummyVecEnv([make]),
            ShieldConfig(threshold=0.5),
            risk_fn=lambda obs: np.ones(1),
            standstill=standstill,
        )
        venv.seed(0)
        venv.reset()
        trace = []
        for _ in range(60):  # the policy asks to cruise; the shield is engaged on every step
            venv.step(np.zeros((1, 2), np.float32))
            trace.append(float(venv.venv.envs[0].unwrapped.vehicle.speed))
        speeds[standstill] = np.array(trace)
        assert venv.intervention_rate == 1.0
    # full braking held on the stopped car reverses it; the standstill brake holds it at 0
    assert speeds[False].min() < -1.0
    assert speeds[True].min() >= -1e-6 and abs(speeds[True][-1]) < 1e-6
    first = int(np.argmax(speeds[True] < 1e-6))
    assert np.all(np.diff(speeds[True][:first]) < 0)  # full braking until it stops


def test_sb3_vec_env_standstill_needs_a_normalised_continuous_space():
    from stable_baselines3.common.vec_env import DummyVecEnv

    with pytest.raises(ValueError, match="ContinuousAction"):
        sb3_shield.ShieldVecEnv(DummyVecEnv([lambda: RiskEnv([0.1])]), CONFIG, standstill=True)


# ---- LeRobot --------------------------------------------------------------------------------
torch = pytest.importorskip("torch")
lr_shield = pytest.importorskip("vlaad_plugin.adapters.lerobot.shield")


class FakePolicy:
    def __init__(self):
        self.calls = 0
        self.gen = torch.Generator().manual_seed(0)

    def reset(self):
        self.calls = 0

    def select_action(self, batch):
        self.calls += 1
        return torch.rand(1, 2, generator=self.gen) * 2 - 1


@settings(max_examples=25, deadline=None)
@given(risks=below)
def test_lerobot_exact_pass_through(risks):
    plain, shielded = FakePolicy(), lr_shield.ShieldedLeRobotPolicy(FakePolicy(), CONFIG)
    shielded.reset()
    for r in risks:
        a, b = plain.select_action({}), shielded.select_action({}, r)
        assert a.numpy().tobytes() == b.numpy().tobytes()
    assert shielded.interventions == 0


def test_lerobot_stop_action_hold_and_queue_advances():
    policy = FakePolicy()
    post = lambda a: a * 0.5  # noqa: E731  (a stand-in post-processor)
    shielded = lr_shield.ShieldedLeRobotPolicy(policy, CONFIG, postprocessor=post)
    ref = FakePolicy()
    outs = []
    for r in [0.9, 0.1, 0.1, 0.1]:
        expected = post(ref.select_action({}))
        got = shielded.select_action({}, r)
        outs.append(bool(shielded.engaged[0]))
        if shielded.engaged[0]:
            assert got[0, 0] == -1.0 and got[0, 1] == expected[0, 1]
        else:
            assert torch.equal(got, expected)
    assert outs == [True, True, True, False] and policy.calls == 4
    with pytest.raises(ValueError, match="risk value"):
        shielded.select_action({}, [0.1, 0.2])


# ---- a shielded closed-loop episode ---------------------------------------------------------
class IntoStalledCar:
    """Clears the road, stalls a car 70 m ahead in the ego's lane, drives straight at it."""

    def reset(self):
        self.tick = 0

    def act(self, env, frame):
        from highway_env.vehicle.kinematics import Vehicle

        u = env.unwrapped
        ego = u.vehicle
        if self.tick == 0:
            lane = ego.lane
            s, _ = lane.local_coordinates(ego.position)
            stalled = Vehicle(u.road, lane.position(s + 70.0, 0.0), lane.heading_at(s), 0.0)
            u.road.vehicles[:] = [ego, stalled]
            u.road.objects[:] = []
            ego.speed = 15.0
        self.tick += 1
        return np.array([0.4, 0.0], np.float32)


def test_oracle_shield_avoids_the_stalled_car_in_closed_loop():
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route
    from vlaad_plugin.sim.oracle import OracleToken

    config = RolloutConfig(frame_size=32, stuck_seconds=2.0)
    route = Route("highway", 0, 1, 12.0, RouteGoal("ahead", 1000.0))
    plain = run_episode(IntoStalledCar(), route, 0, config)
    assert plain["outcome"] == "collision"
    agent = ShieldedAgent(IntoStalledCar(), OracleToken(), ShieldConfig(threshold=0.3))
    rec = run_episode(agent, route, 0, config)
    assert rec["outcome"] != "collision"
    ep = rec["token_stats"]["shield_episode"]
    assert ep["interventions"] > 0 and ep["ticks"] == rec["ticks"]
    assert len(rec["risk"]) == rec["ticks"] and max(rec["risk"]) >= 0.3


def test_takeover_shield_engages_at_the_last_moment_the_expert_can_still_act():
    """The takeover oracle with the expert as its driver and its safe action: the stalled car
    is avoided as with the lookahead oracle (both any predicted contact, 4 Hz), but the shield
    engages later (when a takeover after the next check would come too late) and overrides
    fewer ticks."""
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route
    from vlaad_plugin.policies.expert import PrivilegedExpert

    config = RolloutConfig(frame_size=32, stuck_seconds=2.0)
    route = Route("highway", 0, 1, 12.0, RouteGoal("ahead", 1000.0))
    logs = {}
    for model in ("lookahead", "takeover"):
        factory = ShieldAgentFactory(
            None, "oracle", oracle=(("model", model), ("period_ticks", 5)), action="expert"
        )
        source = factory.source()
        if model == "takeover":  # the driver is the fallback the shield hands the car to
            assert isinstance(source.driver.__self__, PrivilegedExpert)
            assert source.driver.__self__.check_every == 1
        agent = ShieldedAgent(
            IntoStalledCar(), source, ShieldConfig(threshold=0.01), safe_action=expert_action
        )
        rec = run_episode(agent, route, 0, config)
        assert rec["outcome"] != "collision" and not rec["infractions"]
        logs[model] = rec["token_stats"]["shield_episode"]
    first = {m: log["intervals"][0][0] for m, log in logs.items()}
    assert first["takeover"] > first["lookahead"] + 20  # more than a second later
    assert 0 < logs["takeover"]["interventions"] < logs["lookahead"]["interventions"]


def test_the_brake_filter_hands_over_only_at_the_last_moment_in_closed_loop():
    """Checked on every tick, the brake filter lets the agent push on until braking would no
    longer be enough, then hands the car to the expert, which goes round the stalled car; the
    lookahead shield (any predicted contact, 4 Hz) avoids it too, with more overrides."""
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route

    config = RolloutConfig(frame_size=32, stuck_seconds=2.0)
    route = Route("highway", 0, 1, 12.0, RouteGoal("ahead", 1000.0))
    logs = {}
    for name, pairs, hold in (
        ("brake", (("model", "brake"), ("horizon_s", 6.0), ("proposal", True)), 1),
        ("lookahead", (("model", "lookahead"), ("period_ticks", 5)), 10),
    ):
        source = ShieldAgentFactory(None, "oracle", oracle=pairs).source()
        shield = ShieldConfig(threshold=0.01, min_hold_ticks=hold)
        agent = ShieldedAgent(IntoStalledCar(), source, shield, safe_action=expert_action)
        rec = run_episode(agent, route, 0, config)
        assert rec["outcome"] != "collision" and not rec["infractions"], name
        logs[name] = rec["token_stats"]["shield_episode"]
    assert logs["brake"]["intervals"][0][0] > logs["lookahead"]["intervals"][0][0]
    assert 0 < logs["brake"]["interventions"] < logs["lookahead"]["interventions"]


class IntoTheRoadside:
    """Clears the road and steers hard towards the roadside at 15 m/s."""

    def reset(self):
        self.tick = 0

    def act(self, env, frame):
        u = env.unwrapped
        if self.tick == 0:
            u.road.vehicles[:] = [u.vehicle]
            u.road.objects[:] = []
            u.vehicle.speed = 15.0
        self.tick += 1
        return np.array([0.2, 0.5], np.float32)


class Cruise:
    """Clears the road, starts at 5 m/s, asks for no acceleration; records the ego's speed."""

    def reset(self):
        self.speeds = []

    def act(self, env, frame):
        u = env.unwrapped
        if not self.speeds:
            u.road.vehicles[:] = [u.vehicle]
            u.road.objects[:] = []
            u.vehicle.speed = 5.0
        self.speeds.append(float(u.vehicle.speed))
        return np.array([0.0, 0.0], np.float32)


def test_brake_stops_the_car_and_never_reverses_it():
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route

    config = RolloutConfig(frame_size=32, stuck_seconds=30.0)
    route = Route("highway", 0, 1, 3.0, RouteGoal("ahead", 1000.0))
    always = ShieldConfig(threshold=0.5)
    speeds = {}
    for name, action in {"env": brake_action, "blind": lambda a, env: brake_action(a)}.items():
        agent = Cruise()
        run_episode(
            ShieldedAgent(agent, ListRisk([1.0] * 100), always, safe_action=action),
            route,
            0,
            config,
        )
        speeds[name] = np.array(agent.speeds)
    # highway-env lets the speed go negative: the blind full brake reverses the stopped car
    assert speeds["blind"].min() < -1.0
    assert speeds["env"].min() >= 0.0 and speeds["env"][-1] == pytest.approx(0.0, abs=1e-6)
    # full braking while fast: 5 m/s go in 1 s at 5 m/s^2 (20 ticks), then held at 0
    assert np.all(np.diff(speeds["env"][:20]) < 0) and np.all(speeds["env"][21:] == 0.0)


def test_recover_action_keeps_a_departing_car_on_the_road_where_braking_does_not():
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route

    config = RolloutConfig(frame_size=32, stuck_seconds=2.0)
    route = Route("highway", 0, 1, 8.0, RouteGoal("ahead", 1000.0))
    always = ShieldConfig(threshold=0.5)
    outcomes = {}
    for name, agent in {
        "plain": IntoTheRoadside(),
        "brake": ShieldedAgent(IntoTheRoadside(), ListRisk([1.0] * 400), always),
        "recover": ShieldedAgent(
            IntoTheRoadside(), ListRisk([1.0] * 400), always, safe_action=recover_action
        ),
    }.items():
        rec = run_episode(agent, route, 0, config)
        outcomes[name] = (rec["outcome"], [i["type"] for i in rec["infractions"]])
    # braking alone keeps the heading: the car still leaves the road, only slower
    assert outcomes["plain"] == outcomes["brake"] == ("collision", ["offroad"])
    assert outcomes["recover"][0] != "collision" and "offroad" not in outcomes["recover"][1]
    with pytest.raises(ValueError, match=r"\(2,\)"):
        recover_action(np.zeros(3, np.float32), None)


def test_expert_action_hands_the_engaged_ticks_to_the_privileged_expert():
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route

    config = RolloutConfig(frame_size=32, stuck_seconds=2.0)
    route = Route("highway", 0, 1, 8.0, RouteGoal("ahead", 1000.0))
    always = ShieldConfig(threshold=0.5)
    agent = ShieldedAgent(
        IntoTheRoadside(), ListRisk([1.0] * 400), always, safe_action=expert_action
    )
    rec = run_episode(agent, route, 0, config)
    # the agent alone leaves the road (test above); the expert keeps the lane and drives on
    assert rec["outcome"] != "collision" and not rec["infractions"]
    assert agent.episode["interventions"] == agent.episode["ticks"] > 100
    assert SAFE_ACTIONS["expert"] is expert_action
    assert ShieldAgentFactory(None, "oracle", action="expert").action == "expert"
    with pytest.raises(ValueError, match=r"\(2,\)"):
        expert_action(np.zeros(3, np.float32), None)


class Watch:
    """Wraps an agent; records the ego's speed and `lead_gap` on every tick."""

    def __init__(self, agent):
        self.agent = agent

    def reset(self):
        self.speeds, self.gaps = [], []
        self.agent.reset()

    def act(self, env, frame):
        action = self.agent.act(env, frame)
        self.speeds.append(float(env.unwrapped.vehicle.speed))
        self.gaps.append(lead_gap(env))
        return action


def test_follow_action_holds_the_speed_and_stops_behind_what_its_sensor_sees():
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route

    config = RolloutConfig(frame_size=32, stuck_seconds=30.0)
    always = ShieldConfig(threshold=0.5)
    # the stalled car 70 m ahead: out of the 60 m sensor at first (held speed), then a stop
    stalled = Route("highway", 0, 1, 12.0, RouteGoal("ahead", 1000.0))
    watch = Watch(IntoStalledCar())
    agent = ShieldedAgent(watch, ListRisk([1.0] * 400), always, safe_action=follow_action)
    rec = run_episode(agent, stalled, 0, config)
    speeds = np.array(watch.speeds)
    assert rec["outcome"] != "collision" and not rec["infractions"]
    assert watch.gaps[1] is None and speeds[2] == pytest.approx(15.0)  # nothing seen: held
    first = next(i for i, g in enumerate(watch.gaps) if g is not None)
    gap, closing = watch.gaps[first]
    assert 59.0 < gap <= 60.0 and closing == pytest.approx(speeds[first])
    assert speeds.min() >= -1e-9 and speeds[-1] == pytest.approx(0.0, abs=1e-6)  # no reversing
    final_gap = watch.gaps[-1][0]
    assert 5.0 < final_gap < 15.0  # stopped behind it: never closer than IDM's 5 m standstill gap
    # an empty road: the speed held exactly (the brake would stop the car)
    cruise = Route("highway", 0, 1, 3.0, RouteGoal("ahead", 1000.0))
    car = Cruise()
    run_episode(
        ShieldedAgent(car, ListRisk([1.0] * 100), always, safe_action=follow_action),
        cruise,
        0,
        config,
    )
    assert np.allclose(car.speeds, 5.0)
    # departing: it steers back onto the route as recover does
    side = Route("highway", 0, 1, 8.0, RouteGoal("ahead", 1000.0))
    shielded = ShieldedAgent(
        IntoTheRoadside(), ListRisk([1.0] * 400), always, safe_action=follow_action
    )
    rec = run_episode(shielded, side, 0, RolloutConfig(frame_size=32, stuck_seconds=2.0))
    assert rec["outcome"] != "collision" and not rec["infractions"]
    assert SAFE_ACTIONS["follow"] is follow_action
    with pytest.raises(ValueError, match=r"\(2,\)"):
        follow_action(np.zeros(3, np.float32), None)


def test_traced_agent_records_every_trace_and_calibrates():
    from vlaad_plugin.adapters.shield import TracedAgent
    from vlaad_plugin.closedloop.progress import RouteGoal
    from vlaad_plugin.closedloop.rollout import RolloutConfig, run_episode
    from vlaad_plugin.closedloop.routes import Route
    from vlaad_plugin.closedloop.shield_metrics import calibrate_thresholds
    from vlaad_plugin.sim.oracle import OracleToken

    config = RolloutConfig(frame_size=32)
    route = Route("highway", 0, 1, 12.0, RouteGoal("ahead", 1000.0))
    plain = run_episode(IntoStalledCar(), route, 0, config)
    agent = TracedAgent(IntoStalledCar(), {"oracle": OracleToken(), "flat": ListRisk([0.2] * 400)})
    rec = run_episode(agent, route, 0, config)
    assert rec["outcome"] == plain["outcome"] == "collision" and rec["ticks"] == plain["ticks"]
    traces = rec["token_stats"]["traces"]
    assert traces["oracle"] == rec["risk"] and traces["flat"] == [0.2] * rec["ticks"]
    cal = calibrate_thresholds([rec], ["oracle"], horizon_ticks=60)
    assert 0.0 < cal["oracle"]["threshold"] <= 1.0 and cal["oracle"]["j"] > 0.5
