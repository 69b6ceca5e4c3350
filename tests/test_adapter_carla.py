"""RiskTokenAgent: synthetic leaderboard streams through the wrapper, no CARLA server.

Controls are the documented stand-in `VehicleControl`, and also the real `carla.VehicleControl`
when the `carla` client (PyPI, cp312 wheels from 0.9.16) is importable.
"""

import dataclasses
import sys
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlaad_plugin import RiskToken, ScorerConfig, VLAADScorer
from vlaad_plugin.adapters.carla import (
    RISK_KEY,
    RiskTokenAgent,
    VehicleControl,
    bgra_to_rgb,
    brake,
    inject_risk,
    is_risk_injected,
    leaderboard_agent,
)
from vlaad_plugin.shield import RiskShield

SIZE = 16
try:  # optional: the real client, when installed
    import carla
except ImportError:
    carla = None
CONTROLS = [VehicleControl] + ([carla.VehicleControl] if carla is not None else [])


@pytest.fixture(scope="module")
def scorer():
    return VLAADScorer(ScorerConfig.tiny(), seed=0).eval()


@pytest.fixture(params=CONTROLS, ids=lambda c: c.__module__)
def control_class(request):
    return request.param


class FakeAgent:
    """A leaderboard-style agent: records what it is given, returns one control per tick."""

    def __init__(self, host=None, port=None, debug=False, control_class=VehicleControl):
        self.control_class = control_class
        self.seen, self.risks, self.calls = [], [], []
        self.track = "SENSORS"
        self.sensor_interface = None
        self.controls = []

    def setup(self, path_to_conf_file, route_index=None):
        self.calls.append(("setup", path_to_conf_file, route_index))

    def sensors(self):
        return [
            {"type": "sensor.camera.rgb", "id": "rgb_front", "width": SIZE, "height": SIZE},
            {"type": "sensor.speedometer", "id": "speed"},
        ]

    def set_global_plan(self, gps, world):
        self.calls.append(("plan", gps, world))

    def run_step(self, input_data, timestamp):
        self.seen.append((input_data, timestamp))
        self.risks.append(self.vlaad_risk)
        control = self.control_class(throttle=0.7, steer=-0.2, brake=0.0, gear=3)
        self.controls.append(control)
        return control

    def destroy(self):
        self.calls.append(("destroy",))


def stream(ticks, seed=0):
    """Synthetic leaderboard input_data dicts: BGRA camera frames and a speedometer."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (ticks, SIZE, SIZE, 4), dtype=np.uint8)
    return [
        {"rgb_front": (100 + t, frames[t]), "speed": (100 + t, {"speed": 3.0 + t})}
        for t in range(ticks)
    ], frames


def drive(wrapper, inputs):
    return [wrapper.run_step(data, 0.05 * t) for t, data in enumerate(inputs)]


def test_pass_through_without_shield(scorer, control_class):
    inputs, frames = stream(12)
    agent = FakeAgent(control_class=control_class)
    wrapper = RiskTokenAgent(agent, RiskToken(scorer, frame_stride=5))
    controls = drive(wrapper, inputs)
    reference = RiskToken(scorer, frame_stride=5)
    for t, (data, control) in enumerate(zip(inputs, controls, strict=True)):
        assert control is agent.controls[t]  # the agent's own control object, untouched
        assert (control.throttle, control.steer, control.brake, control.gear) == (
            pytest.approx(0.7),
            pytest.approx(-0.2),
            0.0,
            3,
        )
        given_data, timestamp = agent.seen[t]
        assert timestamp == 0.05 * t and RISK_KEY not in data  # the caller's dict is not changed
        assert set(given_data) == set(data) | {RISK_KEY}
        assert all(given_data[k] is data[k] for k in data)  # the same sensor entries
        risk = reference.step(frames[t][..., [2, 1, 0]])  # BGRA -> RGB by hand
        assert given_data[RISK_KEY] == (100 + t, risk) and agent.risks[t] == risk
        assert wrapper.risk == risk if t == len(inputs) - 1 else True


def test_bgra_to_rgb():
    image = np.zeros((2, 3, 4), np.uint8)
    image[..., 0], image[..., 1], image[..., 2], image[..., 3] = 10, 20, 30, 255  # B, G, R, A
    rgb = bgra_to_rgb(image)
    assert rgb.shape == (2, 3, 3) and rgb.flags.c_contiguous
    assert rgb[0, 0].tolist() == [30, 20, 10]
    with pytest.raises(ValueError, match=r"sensor 'rgb_front' must deliver a BGRA uint8 image"):
        bgra_to_rgb(image.astype(np.float32), "rgb_front")
    with pytest.raises(ValueError, match=r"got shape \(2, 3\)"):
        bgra_to_rgb(image[..., 0], "rgb_front")


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 14), st.integers(0, 13), st.integers(1, 5), st.integers(0, 2**31 - 1))
def test_causality_later_frames_never_change_earlier_risks(scorer, ticks, cut, stride, seed):
    cut = min(cut, ticks - 1)
    inputs, frames = stream(ticks)
    other, _ = stream(ticks, seed=seed + 1)
    changed = inputs[: cut + 1] + other[cut + 1 :]
    a, b = FakeAgent(), FakeAgent()
    drive(RiskTokenAgent(a, RiskToken(scorer, frame_stride=stride)), inputs)
    drive(RiskTokenAgent(b, RiskToken(scorer, frame_stride=stride)), changed)
    assert a.risks[: cut + 1] == b.risks[: cut + 1]


def test_shield_brakes_with_a_new_control(scorer, control_class):
    inputs, _ = stream(6)
    agent = FakeAgent(control_class=control_class)
    shield = RiskShield(threshold=1e-6, min_hold_ticks=1)  # always engaged
    controls = drive(RiskTokenAgent(agent, RiskToken(scorer), shield=shield), inputs)
    for mine, theirs in zip(controls, agent.controls, strict=True):
        assert mine is not theirs and type(mine) is type(theirs)
        assert (mine.throttle, mine.brake, mine.gear) == (0.0, 1.0, 3)
        assert mine.steer == pytest.approx(theirs.steer)
        assert theirs.throttle == pytest.approx(0.7) and theirs.brake == 0.0  # agent's untouched
    assert shield.interventions == 6


def test_shield_below_threshold_is_exact_pass_through(scorer):
    inputs, _ = stream(8)
    agent = FakeAgent()
    shield = RiskShield(threshold=1.0)
    controls = drive(RiskTokenAgent(agent, RiskToken(scorer), shield=shield), inputs)
    assert all(c is o for c, o in zip(controls, agent.controls, strict=True))
    assert shield.ticks == 8 and shield.interventions == 0


def test_brake_keeps_every_other_field(control_class):
    control = control_class(throttle=0.4, steer=0.3, brake=0.0, hand_brake=True, reverse=True)
    control.gear, control.manual_gear_shift = 2, True
    braked = brake(control)
    assert (braked.throttle, braked.brake, braked.hand_brake, braked.reverse) == (0, 1, True, True)
    assert (braked.gear, braked.manual_gear_shift) == (2, True)
    assert control.throttle == pytest.approx(0.4)


@pytest.mark.skipif(carla is None, reason="the carla client is not installed")
def test_stand_in_has_carla_fields():
    real = carla.VehicleControl()
    names = [f.name for f in dataclasses.fields(VehicleControl)]
    assert all(hasattr(real, n) for n in names)
    assert [getattr(real, n) for n in names] == [getattr(VehicleControl(), n) for n in names]


def test_wrong_camera_and_bad_images_are_clear_errors(scorer):
    wrapper = RiskTokenAgent(FakeAgent(), RiskToken(scorer), camera="rgb_left")
    with pytest.raises(ValueError, match=r"camera 'rgb_left' is not one of the agent's sensors"):
        wrapper.sensors()
    inputs, _ = stream(1)
    with pytest.raises(
        ValueError,
        match=r"camera 'rgb_left' is not in input_data; available sensor ids: \['rgb_front', "
        r"'speed'\]",
    ):
        wrapper.run_step(inputs[0], 0.0)
    good = RiskTokenAgent(FakeAgent(), RiskToken(scorer))
    assert [s["id"] for s in good.sensors()] == ["rgb_front", "speed"]  # nothing added
    bad = {"rgb_front": (1, np.zeros((SIZE, SIZE, 4), np.float32))}
    with pytest.raises(ValueError, match=r"sensor 'rgb_front' must deliver a BGRA uint8 image"):
        good.run_step(bad, 0.0)
    with pytest.raises(ValueError, match=r"must be \(frame_number, image\)"):
        good.run_step({"rgb_front": np.zeros((SIZE, SIZE, 4), np.uint8)}, 0.0)
    with pytest.raises(TypeError, match="token must be a RiskToken"):
        RiskTokenAgent(FakeAgent(), scorer)


def test_leaderboard_api_passes_through(scorer):
    agent = FakeAgent()
    shield = RiskShield(threshold=1e-6)
    wrapper = RiskTokenAgent(agent, RiskToken(scorer, frame_stride=1), shield=shield)
    wrapper.setup("conf", "route-3")
    wrapper.set_global_plan(["gps"], ["world"])
    assert wrapper.track == "SENSORS"
    wrapper.track = "MAP"
    assert agent.track == "MAP" and wrapper.unwrapped is agent
    drive(wrapper, stream(3)[0])
    assert shield.engaged and wrapper.token.num_streams == 1
    wrapper.destroy()
    assert agent.calls == [("setup", "conf", "route-3"), ("plan", ["gps"], ["world"]), ("destroy",)]
    assert wrapper.token.num_streams is None and not shield.engaged and wrapper.risk is None
    assert RiskTokenAgent.get_ros_version() == -1
    assert is_risk_injected(inject_risk(agent, RiskToken(scorer))) and not is_risk_injected(agent)


def test_leaderboard_entry_class_and_call(scorer, monkeypatch):
    cls = leaderboard_agent(
        FakeAgent, lambda: RiskToken(scorer, asynchronous=True), make_shield=RiskShield
    )
    assert cls.__name__ == "RiskFakeAgent" and cls.get_ros_version() == -1
    wrapper = cls("localhost", 2000, False)
    assert isinstance(wrapper.agent, FakeAgent) and wrapper.owns_token

    inputs, _ = stream(3)
    clock = types.SimpleNamespace(frame=0)

    class SensorInterface:
        def get_data(self, frame):
            return inputs[frame]

    wrapper.agent.sensor_interface = SensorInterface()
    timer = types.ModuleType("srunner.scenariomanager.timer")
    timer.GameTime = types.SimpleNamespace(
        get_frame=lambda: clock.frame, get_time=lambda: 0.05 * clock.frame
    )
    monkeypatch.setitem(sys.modules, "srunner", types.ModuleType("srunner"))
    monkeypatch.setitem(sys.modules, "srunner.scenariomanager", types.ModuleType("sm"))
    monkeypatch.setitem(sys.modules, "srunner.scenariomanager.timer", timer)
    for frame in range(3):
        clock.frame = frame
        control = wrapper()
        assert control.manual_gear_shift is False
        assert wrapper.agent.seen[-1][1] == pytest.approx(0.05 * frame)
        assert wrapper.agent.seen[-1][0][RISK_KEY][0] == 100 + frame
    wrapper.destroy()
    with pytest.raises(RuntimeError, match="closed"):  # its own token: closed with the agent
        wrapper.token.step(np.zeros((SIZE, SIZE, 3), np.uint8))
