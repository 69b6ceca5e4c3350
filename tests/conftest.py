"""Shared test setup: headless rendering, offline hubs, deterministic small thread pools."""

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_a_temporary_folder(tmp_path_factory):
    """SB3's ``learn()`` makes a log folder (``$SB3_LOGDIR``, else /tmp/SB3-<time>) each call."""
    old = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3-logs"))
    yield
    if old is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = old


@pytest.fixture(scope="session")
def stock_highway_frames():
    """12 frames `(12, 150, 600, 3)` of a plain ``gym.make("highway-fast-v0",
    render_mode="rgb_array")`` agent (seed 5, IDLE): highway-env's stock viewer, as users have it."""
    gym = pytest.importorskip("gymnasium")
    import highway_env  # noqa: F401  (registers the envs)

    env = gym.make("highway-fast-v0", render_mode="rgb_array")
    env.reset(seed=5)
    frames = [env.render()]
    for _ in range(11):
        env.step(1)
        frames.append(env.render())
    env.close()
    return np.stack(frames)
