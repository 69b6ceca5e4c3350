"""`vlaad_plugin.sim.navigation`: the route command and target point a policy is given."""

from __future__ import annotations

import numpy as np

from vlaad_plugin.sim.env import make_env
from vlaad_plugin.sim.navigation import TARGET_DISTANCE_M, navigation_command, route_target_point


def test_highway_command_and_target_point_ahead():
    env = make_env("highway", variant=0, frame_size=32, observation="none")
    try:
        env.reset(seed=0)
        assert navigation_command(env) == 0  # no destination: follow the road
        tp = route_target_point(env)
        assert tp.shape == (2,) and tp.dtype == np.float32
        assert abs(float(np.hypot(*tp)) - TARGET_DISTANCE_M) < 1.0 and tp[0] > 0
    finally:
        env.close()


def test_intersection_command_names_the_destination():
    env = make_env("intersection", variant=0, frame_size=32, observation="none")
    try:
        env.reset(seed=0)
        assert navigation_command(env) >= 0
        assert np.isfinite(route_target_point(env)).all()
    finally:
        env.close()
