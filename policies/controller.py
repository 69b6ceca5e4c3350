"""Waypoints + target speed -> highway-env continuous actions, and the closed-loop TF++-style agent.

The controller follows TF++'s agent: two PID controllers with a windowed integral (the mean of the
last ``window`` errors) and a one-step derivative. Lateral: pure pursuit on the predicted path
gives a steering angle that the steering PID tracks (``kp = 1, ki = kd = 0`` is plain pure
pursuit). Longitudinal: a signed PID on the clipped speed error gives an acceleration, with a hard
brake when the target speed is (near) zero or the ego is much faster than the target.

Conventions: waypoints are in the ego frame, x forward, **y left**, metres (the privileged expert's
``plan`` frame). highway-env's ``ContinuousAction`` is ``[acceleration, steering]`` in
``[-1, 1]``, mapped linearly to ``[-5, 5]`` m/s² and ``[-π/4, π/4]`` rad; a positive steering
angle increases the heading, which in highway-env's world frame (y pointing to the vehicle's right
when drawn) turns the car to the *right* — hence ``steering_sign = -1`` by default.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlaad_plugin.rates import DEFAULT_RATES
from vlaad_plugin.strict import StrictConfig, check_choice, check_float, check_int
from vlaad_plugin.windows import TickHistory

__all__ = ["ControllerConfig", "WindowedPID", "WaypointController", "TFPPAgent"]


@dataclass(frozen=True)
class ControllerConfig(StrictConfig):
    """Gains and limits of :class:`WaypointController`.

    Attributes:
        control_hz: tick rate the controller is called at (`DEFAULT_RATES`: 20, as TF++).
        wheelbase: bicycle-model length; highway-env's heading rate is
            ``v sin(beta) / (LENGTH / 2)`` with ``tan(beta) = tan(delta) / 2`` and LENGTH 5 m.
        lookahead_min: minimum pure-pursuit look-ahead distance (m).
        lookahead_time: look-ahead grows as ``lookahead_time * speed`` (s).
        steer_kp, steer_ki, steer_kd: steering PID gains (on the pure-pursuit angle, rad).
        steer_window: steering integral window in ticks (20 in TF++).
        speed_kp, speed_ki, speed_kd: speed PID gains (m/s² per m/s of error).
        speed_window: speed integral window in ticks.
        max_speed_error: the speed error is clipped to ``±max_speed_error`` m/s.
        brake_speed: target speeds below this (m/s) brake fully.
        brake_ratio: brake fully when ``speed > brake_ratio * target_speed``.
        max_acceleration: |acceleration| mapped to action 1 (highway-env: 5 m/s²).
        max_steering: |steering| mapped to action 1 (highway-env: π/4 rad).
        steering_sign: multiplies the steering angle (y-left waypoints -> highway-env steering).
    """

    control_hz: float = DEFAULT_RATES.control_hz
    wheelbase: float = 5.0
    lookahead_min: float = 4.0
    lookahead_time: float = 0.4
    steer_kp: float = 1.0
    steer_ki: float = 0.0
    steer_kd: float = 0.0
    steer_window: int = 20
    speed_kp: float = 1.5
    speed_ki: float = 0.2
    speed_kd: float = 0.0
    speed_window: int = 20
    max_speed_error: float = 5.0
    brake_speed: float = 0.4
    brake_ratio: float = 1.25
    max_acceleration: float = 5.0
    max_steering: float = math.pi / 4
    steering_sign: float = -1.0

    def __post_init__(self) -> None:
        for name in (
            "control_hz",
            "wheelbase",
            "lookahead_min",
            "max_speed_error",
            "max_acceleration",
            "max_steering",
        ):
            check_float(self, name, minimum=0.0, inclusive=False)
        for name in (
            "lookahead_time",
            "steer_kp",
            "steer_ki",
            "steer_kd",
            "speed_kp",
            "speed_ki",
            "speed_kd",
            "brake_speed",
        ):
            check_float(self, name, minimum=0.0)
        for name in ("steer_window", "speed_window"):
            check_int(self, name, minimum=1)
        check_float(self, "brake_ratio", minimum=1.0, inclusive=False)
        check_choice(self, "steering_sign", (-1.0, 1.0))


class WindowedPID:
    """PID whose integral is the mean of the last ``window`` errors (TF++'s PIDController)."""

    def __init__(self, kp: float, ki: float, kd: float, window: int) -> None:
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self._window: deque[float] = deque([0.0] * window, maxlen=window)

    def reset(self) -> None:
        for i in range(len(self._window)):
            self._window[i] = 0.0

    def step(self, error: float) -> float:
        self._window.append(float(error))
        integral = float(np.mean(self._window))
        derivative = self._window[-1] - self._window[-2] if len(self._window) > 1 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


class WaypointController:
    """Maps (waypoints, target speed, current speed) to a highway-env action ``(2,)`` in [-1, 1]."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        c = self.config
        self.steer_pid = WindowedPID(c.steer_kp, c.steer_ki, c.steer_kd, c.steer_window)
        self.speed_pid = WindowedPID(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window)

    def reset(self) -> None:
        self.steer_pid.reset()
        self.speed_pid.reset()

    def aim_point(self, waypoints: np.ndarray, speed: float) -> np.ndarray:
        """Point at arc length ``max(lookahead_min, lookahead_time * speed)`` along the path."""
        c = self.config
        lookahead = max(c.lookahead_min, c.lookahead_time * max(speed, 0.0))
        path = np.concatenate([np.zeros((1, 2)), waypoints], axis=0)  # (W+1, 2) from the ego
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)  # (W,)
        cum = np.concatenate([[0.0], np.cumsum(seg)])  # (W+1,)
        if cum[-1] < 1e-6:
            return np.array([lookahead, 0.0])  # no motion planned: aim straight ahead
        if lookahead >= cum[-1]:
            # Extend the last segment (or the whole chord) straight beyond the path's end.
            last = path[-1] - path[-2] if seg[-1] > 1e-6 else path[-1]
            direction = last / max(np.linalg.norm(last), 1e-6)
            return path[-1] + direction * (lookahead - cum[-1])
        i = int(np.searchsorted(cum, lookahead, side="right") - 1)
        frac = (lookahead - cum[i]) / max(seg[i], 1e-6)
        return path[i] + frac * (path[i + 1] - path[i])

    def steering_angle(self, waypoints: np.ndarray, speed: float) -> float:
        """Pure-pursuit front-wheel angle (rad, positive = towards +y, i.e. left)."""
        c = self.config
        aim = self.aim_point(waypoints, speed)
        dist = float(np.hypot(aim[0], aim[1]))
        alpha = math.atan2(aim[1], aim[0])
        curvature = 2.0 * math.sin(alpha) / max(dist, 1e-6)
        # highway-env: heading rate = v sin(beta) / (L/2) and tan(beta) = tan(delta) / 2.
        sin_beta = float(np.clip(curvature * c.wheelbase / 2.0, -0.999, 0.999))
        return math.atan(2.0 * math.tan(math.asin(sin_beta)))

    def acceleration(self, speed: float, target_speed: float) -> float:
        """Longitudinal command in m/s² (negative brakes)."""
        c = self.config
        if target_speed < c.brake_speed or speed > c.brake_ratio * max(target_speed, 1e-6):
            self.speed_pid.step(0.0)
            return -c.max_acceleration
        error = float(np.clip(target_speed - speed, -c.max_speed_error, c.max_speed_error))
        return self.speed_pid.step(error)

    def __call__(self, waypoints: Any, target_speed: float, speed: float) -> np.ndarray:
        """Returns ``[acceleration, steering]`` float32 in [-1, 1] for highway-env."""
        wp = np.asarray(
            waypoints.detach().cpu() if isinstance(waypoints, torch.Tensor) else waypoints,
            dtype=np.float64,
        )
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 1:
            raise ValueError(f"waypoints must be (W, 2) ego-frame metres, got {wp.shape}")
        if not np.isfinite(wp).all():
            raise ValueError("waypoints contain NaN/inf")
        c = self.config
        steer = self.steer_pid.step(self.steering_angle(wp, float(speed)))
        accel = self.acceleration(float(speed), float(target_speed))
        action = np.array(
            [accel / c.max_acceleration, c.steering_sign * steer / c.max_steering], dtype=np.float32
        )
        return np.clip(action, -1.0, 1.0)


class TFPPAgent:
    """Closed-loop agent: observation -> policy -> controller -> highway-env action.

    Args:
        policy: a :class:`~vlaad_plugin.policies.TFPPStylePolicy` (risk-injected when ``token`` is
            given).
        controller: a :class:`WaypointController` (default gains when omitted).
        token: optional :class:`vlaad_plugin.RiskToken`; stepped with the frame on *every* tick
            (causal: the risk at tick t uses frames up to t) and fed to the policy as ``risk=``.
            A policy injected with ``risk_history=H`` gets the token's last H values,
            ``history_stride`` ticks apart (`vlaad_plugin.windows.TickHistory`).
        history_stride: ticks between the values of a history input (the risk history above, and
            the frames of a policy with ``config.frame_history > 1``): the ticks between two
            training rows stored at the frame rate (`DEFAULT_RATES`' frame stride, 5 at 20 Hz),
            so the closed loop feeds what training fed.

    ``reset()`` at every episode start; ``act(frame, speed, command)`` once per tick. ``act_env``
    reads frame and speed from a highway-env env. ``last`` holds the latest waypoints, target
    speed and risk.
    """

    def __init__(
        self,
        policy,
        controller: WaypointController | None = None,
        token=None,
        history_stride: int = DEFAULT_RATES.frame_stride,
    ) -> None:
        reads_risk = bool(getattr(policy, "reads_risk", False))  # set by adapters.tfpp
        if token is not None and not reads_risk:
            raise ValueError(
                "a RiskToken was given but the policy has no risk input: apply "
                "vlaad_plugin.adapters.tfpp.inject_risk(policy) first"
            )
        if token is None and reads_risk:
            raise ValueError("the policy is risk-injected: pass token= (a RiskToken)")
        self.policy = policy.eval()
        self.controller = controller or WaypointController()
        self.token = token
        self.last: dict[str, Any] = {}
        length = int(getattr(policy, "risk_history_length", 1))  # set by adapters.tfpp
        self._risk_history = TickHistory(length, history_stride) if length > 1 else None
        frames = policy.config.frame_history
        self._frame_history = TickHistory(frames, history_stride) if frames > 1 else None

    def reset(self) -> None:
        self.controller.reset()
        if self.token is not None:
            self.token.reset()
        self.last = {}
        for history in (self._risk_history, self._frame_history):
            if history is not None:
                history.reset()

    def _risk_input(self, risk: float) -> torch.Tensor:
        """The policy's ``risk=`` for this tick: ``(1,)``, or ``(1, H)`` for a history policy."""
        if self._risk_history is None:
            return torch.tensor([risk])
        return torch.from_numpy(self._risk_history.push(np.float32(risk)))[None]  # (1, H)

    @torch.no_grad()
    def act(self, frame: np.ndarray, speed: float, command: int = 0, target_point=None):
        """One tick: ``frame`` (S, S, 3) uint8 -> action ``(2,)`` float32 in [-1, 1]."""
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[-1] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frame must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
        kwargs: dict[str, Any] = {}
        risk = None
        if self.token is not None:
            risk = float(self.token.step(frame))
            kwargs["risk"] = self._risk_input(risk)
        tp = None if target_point is None else torch.as_tensor(target_point).reshape(1, 2)
        image = frame if self._frame_history is None else self._frame_history.push(frame)
        out = self.policy(
            torch.from_numpy(image)[None],  # (1, [F,] S, S, 3)
            torch.tensor([float(speed)]),
            torch.tensor([int(command)]),
            tp,
            **kwargs,
        )
        waypoints = out.waypoints[0].cpu().numpy()  # (W, 2)
        target_speed = float(self.policy.target_speed(out.speed_logits)[0])
        action = self.controller(waypoints, target_speed, float(speed))
        self.last = {
            "waypoints": waypoints,
            "target_speed": target_speed,
            "risk": risk,
            "action": action,
        }
        return action

    def act_env(self, env, command: int | None = None, target_point=None) -> np.ndarray:
        """Render the env's frame (``vlaad_plugin.sim.render_frame``) and act on it.

        ``command`` defaults to ``vlaad_plugin.sim.navigation.navigation_command(env)`` and, for a
        policy with ``use_target_point``, ``target_point`` to the route's target point
        (``vlaad_plugin.sim.navigation.route_target_point``), as in training.
        """
        # The simulator needs the [highway] extra; the policy itself does not.
        from vlaad_plugin.sim.env import render_frame
        from vlaad_plugin.sim.navigation import navigation_command, route_target_point

        if command is None:
            command = navigation_command(env)
        if target_point is None and self.policy.config.use_target_point:
            target_point = route_target_point(env)
        frame = render_frame(env)
        speed = float(env.unwrapped.vehicle.speed)
        return self.act(frame, speed, command, target_point)
