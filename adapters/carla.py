"""CARLA leaderboard agents that take the risk token: `RiskTokenAgent` wraps any leaderboard agent.

The wrapper speaks the leaderboard's agent API (leaderboard 2.0's `AutonomousAgent` and
carla_garage's variant: `setup`, `sensors()`, `run_step(input_data, timestamp)`, `destroy`,
`set_global_plan`, `__call__`, `track`, `sensor_interface`, `get_ros_version`) and passes every
call through to the wrapped agent, explicitly (no `__getattr__` forwarding: reach the wrapped
agent as `.agent`). On each 20 Hz tick it

1. steps the token on the chosen camera: `input_data[camera] = (frame_number, BGRA uint8
   (H, W, 4))` as the leaderboard's `SensorInterface` delivers it, converted to RGB (the token
   takes a frame only every `frame_stride` ticks; other ticks skip the conversion);
2. hands the risk to the wrapped agent as `input_data["vlaad_risk"] = (frame_number, risk)` (a
   copy of `input_data` with that one key added) and as the attribute `agent.vlaad_risk`;
3. optionally applies a `RiskShield`: while it is engaged, the returned control is a *new*
   control with throttle 0 and brake 1 (steer and the rest kept). The agent's own control object
   is never modified (carla_garage's agent reuses it for its Kalman filter and action repeat).

No sensor is added to `sensors()`: the leaderboard rejects unknown sensor types. The `carla` client
is not needed here (controls are copied through their own type); `VehicleControl` below is a
documented stand-in with carla's fields for code and tests without the client.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaad_plugin.shield import RiskShield
from vlaad_plugin.token import RiskToken

__all__ = [
    "RISK_KEY",
    "RiskTokenAgent",
    "VehicleControl",
    "bgra_to_rgb",
    "brake",
    "inject_risk",
    "is_risk_injected",
    "leaderboard_agent",
]

RISK_KEY = "vlaad_risk"
"""The `input_data` key (and agent attribute) that carries the risk to the wrapped agent."""


@dataclass
class VehicleControl:
    """A stand-in for `carla.VehicleControl` (CARLA 0.9.x): the same fields, defaults and keyword
    constructor, for tests and tools that run without the `carla` client. Mutable, like carla's."""

    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0
    hand_brake: bool = False
    reverse: bool = False
    manual_gear_shift: bool = False
    gear: int = 0


def brake(control: Any) -> Any:
    """A new control of the same type: throttle 0, brake 1, every other field copied."""
    return type(control)(
        throttle=0.0,
        steer=control.steer,
        brake=1.0,
        hand_brake=control.hand_brake,
        reverse=control.reverse,
        manual_gear_shift=control.manual_gear_shift,
        gear=control.gear,
    )


def bgra_to_rgb(image: Any, sensor_id: str = "camera") -> np.ndarray:
    """A leaderboard camera image `(H, W, 4)` BGRA uint8 -> `(H, W, 3)` RGB uint8 (a copy)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        what = image.dtype if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(
            f"sensor {sensor_id!r} must deliver a BGRA uint8 image (H, W, 4) as the leaderboard's "
            f"SensorInterface does; got {what} — is {sensor_id!r} an RGB camera?"
        )
    if image.ndim != 3 or image.shape[-1] not in (3, 4):
        raise ValueError(
            f"sensor {sensor_id!r} must deliver a BGRA image (H, W, 4); got shape {image.shape} "
            f"— is {sensor_id!r} an RGB camera?"
        )
    return np.ascontiguousarray(image[..., 2::-1])  # (H, W, 3): B, G, R -> R, G, B


class RiskTokenAgent:
    """A leaderboard agent that runs the risk token beside the agent it wraps.

    Args:
        agent: the leaderboard agent (an `AutonomousAgent` or anything with its methods).
        token: a `RiskToken` (one stream); `asynchronous=True` keeps the 20 Hz deadline at base
            size. It is reset when the agent is destroyed (closed too when `owns_token`).
        camera: the sensor id of the RGB camera the token watches (TF++: "rgb_front").
        shield: an optional `RiskShield` that brakes while the risk is high (None: pass-through).
        owns_token: close the token in `destroy` (set by `leaderboard_agent`, which makes it).

    Attributes:
        risk: the last tick's risk (None before the first tick).
    """

    def __init__(
        self,
        agent: Any,
        token: RiskToken,
        camera: str = "rgb_front",
        shield: RiskShield | None = None,
        *,
        owns_token: bool = False,
    ) -> None:
        if not isinstance(token, RiskToken):
            raise TypeError(f"token must be a RiskToken, got {type(token).__name__}")
        if shield is not None and not isinstance(shield, RiskShield):
            raise TypeError(f"shield must be a RiskShield or None, got {type(shield).__name__}")
        if not callable(getattr(agent, "run_step", None)):
            raise TypeError(f"agent must be a leaderboard agent with run_step, got {agent!r}")
        self.agent = agent
        self.token = token
        self.camera = camera
        self.shield = shield
        self.owns_token = owns_token
        self.risk: float | None = None

    # ------------------------------------------------------------------ the leaderboard API
    def setup(self, path_to_conf_file: Any, *args: Any, **kwargs: Any) -> Any:
        """The wrapped agent's `setup` (carla_garage adds `route_index`: passed through)."""
        return self.agent.setup(path_to_conf_file, *args, **kwargs)

    def sensors(self) -> list[dict]:
        """The wrapped agent's sensors, unchanged; raises if `camera` is not among them."""
        sensors = self.agent.sensors()
        ids = [s.get("id") for s in sensors]
        if self.camera not in ids:
            raise ValueError(
                f"camera {self.camera!r} is not one of the agent's sensors {ids}; pass "
                "camera=<the id of its RGB camera> to RiskTokenAgent"
            )
        return sensors

    def set_global_plan(self, global_plan_gps: Any, global_plan_world_coord: Any, *args, **kw):
        return self.agent.set_global_plan(global_plan_gps, global_plan_world_coord, *args, **kw)

    def run_step(self, input_data: Mapping[str, Any], timestamp: float, *args: Any, **kw: Any):
        """One 20 Hz tick: step the token, hand the risk on, run the agent, apply the shield."""
        frame_number, risk = self.step_token(input_data)
        self.risk = risk
        self.agent.vlaad_risk = risk
        data = dict(input_data)
        data[RISK_KEY] = (frame_number, risk)
        control = self.agent.run_step(data, timestamp, *args, **kw)
        if self.shield is not None and self.shield.update(risk):
            return brake(control)
        return control

    def destroy(self, *args: Any, **kwargs: Any) -> Any:
        """End of route: the wrapped agent's `destroy`; the token and shield start afresh."""
        try:
            return self.agent.destroy(*args, **kwargs)
        finally:
            if self.owns_token:
                self.token.close()
            else:
                self.token.reset()
            if self.shield is not None:
                self.shield.reset()
            self.risk = None

    def __call__(self) -> Any:
        """The leaderboard's tick (`AutonomousAgent.__call__`), routed through this `run_step`."""
        # srunner (scenario_runner) is only there inside a leaderboard run: imported on use.
        from srunner.scenariomanager.timer import GameTime

        get_data = self.sensor_interface.get_data
        takes_frame = bool(inspect.signature(get_data).parameters)  # 2.0: get_data(frame)
        input_data = get_data(GameTime.get_frame()) if takes_frame else get_data()
        control = self.run_step(input_data, GameTime.get_time())
        control.manual_gear_shift = False
        return control

    @staticmethod
    def get_ros_version() -> int:
        """Not a ROS agent (leaderboard 2.0 asks the class before making it)."""
        return -1

    @property
    def track(self) -> Any:
        return self.agent.track

    @track.setter
    def track(self, value: Any) -> None:
        self.agent.track = value

    @property
    def sensor_interface(self) -> Any:
        return self.agent.sensor_interface

    @property
    def unwrapped(self) -> Any:
        """The innermost wrapped agent (through nested `RiskTokenAgent`s)."""
        agent = self.agent
        while isinstance(agent, RiskTokenAgent):
            agent = agent.agent
        return agent

    # ------------------------------------------------------------------ the token
    def step_token(self, input_data: Mapping[str, Any]) -> tuple[Any, float]:
        """`(frame_number, risk)` of this tick from the camera's entry of `input_data`."""
        entry = input_data.get(self.camera) if isinstance(input_data, Mapping) else None
        if entry is None:
            ids = list(input_data) if isinstance(input_data, Mapping) else type(input_data)
            raise ValueError(
                f"camera {self.camera!r} is not in input_data; available sensor ids: {ids}"
            )
        if not (isinstance(entry, tuple | list) and len(entry) == 2):
            raise ValueError(
                f"input_data[{self.camera!r}] must be (frame_number, image) as the leaderboard "
                f"delivers it; got {type(entry).__name__}"
            )
        frame_number, image = entry
        token = self.token
        if token.num_streams is not None and not token.needs_frame.any():
            return frame_number, float(token.step(None))  # no frame due: skip the conversion
        return frame_number, float(token.step(bgra_to_rgb(image, self.camera)))


def inject_risk(agent: Any, token: RiskToken, **kwargs: Any) -> RiskTokenAgent:
    """The adapter verb: `RiskTokenAgent(agent, token, **kwargs)` (a runtime wrapper: no new
    parameters, so nothing to save or load)."""
    return RiskTokenAgent(agent, token, **kwargs)


def is_risk_injected(agent: Any) -> bool:
    """True when `agent` is a `RiskTokenAgent`."""
    return isinstance(agent, RiskTokenAgent)


def leaderboard_agent(
    agent_class: type,
    make_token: Callable[[], RiskToken],
    *,
    camera: str = "rgb_front",
    make_shield: Callable[[], RiskShield] | None = None,
    name: str | None = None,
) -> type:
    """A class the leaderboard can instantiate (`Cls(host, port, debug)`) that wraps `agent_class`.

    Each instance makes its own token (closed in `destroy`) and shield. Use it in the agent module
    given to `leaderboard_evaluator.py --agent`, with `get_entry_point()` returning its name.
    """

    def __init__(self, carla_host, carla_port, debug=False, *args, **kwargs):
        RiskTokenAgent.__init__(
            self,
            agent_class(carla_host, carla_port, debug, *args, **kwargs),
            make_token(),
            camera=camera,
            shield=make_shield() if make_shield is not None else None,
            owns_token=True,
        )

    cls_name = name or f"Risk{agent_class.__name__}"
    doc = f"`{agent_class.__name__}` with the VLAAD risk token (made by `leaderboard_agent`)."
    return type(cls_name, (RiskTokenAgent,), {"__init__": __init__, "__doc__": doc})
