"""Cameras: which renderer films an episode — the project's square top-down render or stock ones.

`vlaad_plugin.sim` films with its own render (`render_frame`: an S×S frame, ego centred, a fixed
metres-per-frame view). Users of plain highway-env film with highway-env's *stock* viewer
settings instead: the ``screen_width``/``screen_height``/``scaling``/``centering_position`` of the
env they `gym.make` (highway-fast 600×150 at 5.5 px/m with the ego at 30 % from the left, merge
the same, roundabout 600×600 at 5.5, intersection 600×600 at 7.15, both centred at [0.5, 0.6]).
`StockCamera` holds one such setting, `stock_camera` gives the stock one for a scenario
(optionally drawn from a range around it), and `render_camera` films with it. Both renders share
`draw_frame`: crashed actors keep their colours (no red label leak) and pedestrians are drawn.
"""

from __future__ import annotations

import importlib
import math
import os
from dataclasses import dataclass

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # before pygame initialises a display

import numpy as np  # noqa: E402

from vlaad_plugin.sim import road_drawing  # noqa: E402
from vlaad_plugin.sim.actors import Pedestrian  # noqa: E402
from vlaad_plugin.strict import StrictConfig, check_float, check_int  # noqa: E402

__all__ = [
    "CAMERAS",
    "STOCK_ENV_IDS",
    "PEDESTRIAN_COLOR",
    "StockCamera",
    "check_scaling_range",
    "scaling_factor",
    "stock_camera",
    "draw_frame",
    "render_camera",
]

CAMERAS = ("sim", "stock", "mixed")
"""Collection cameras: the project's render, the stock highway-env render, or both per episode."""
STOCK_ENV_IDS = {
    "highway": "highway-fast-v0",
    "highway-blocked": "highway-fast-v0",
    "merge": "merge-v0",
    "roundabout": "roundabout-v0",
    "intersection": "intersection-v0",
}
"""The stock highway-env env whose viewer settings film each `SCENARIOS` key."""
PEDESTRIAN_COLOR = (200, 0, 150)


@dataclass(frozen=True)
class StockCamera(StrictConfig):
    """One highway-env viewer setting (recorded per clip in the manifest's ``meta["camera"]``).

    Attributes:
        env_id: the stock env the defaults come from.
        screen_width / screen_height: frame size [px] (frames are height × width).
        scaling: pixels per metre.
        centering_position: where the filmed vehicle sits, as fractions of width and height.
        family: ``"stock"`` (the only family with a viewer setting; the sim render has none).
    """

    env_id: str
    screen_width: int
    screen_height: int
    scaling: float
    centering_position: tuple[float, float]
    family: str = "stock"

    def __post_init__(self) -> None:
        if isinstance(self.centering_position, list):
            object.__setattr__(self, "centering_position", tuple(self.centering_position))
        check_int(self, "screen_width", minimum=16, maximum=4096)
        check_int(self, "screen_height", minimum=16, maximum=4096)
        check_float(self, "scaling", minimum=0.0, inclusive=False)
        c = self.centering_position
        if len(c) != 2 or not all(isinstance(v, int | float) and 0 <= v <= 1 for v in c):
            raise ValueError(
                f"StockCamera.centering_position: expected two fractions in [0, 1], got {c!r}"
            )
        if self.family != "stock":
            raise ValueError(f"StockCamera.family: expected 'stock', got {self.family!r}")

    def viewer_config(self, base: dict) -> dict:
        """``base`` (the env's config) with this camera's viewer keys, offscreen."""
        return {
            **base,
            "screen_width": self.screen_width,
            "screen_height": self.screen_height,
            "scaling": self.scaling,
            "centering_position": list(self.centering_position),
            "offscreen_rendering": True,
        }


def _stock_defaults(env_id: str) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    module, _, name = gym.spec(env_id).entry_point.partition(":")
    cls = getattr(importlib.import_module(module), name)
    return cls.default_config()


def check_scaling_range(config, name: str) -> None:
    """``config.<name>`` is a ``(lo, hi)`` viewer-scaling range: finite numbers, 0 < lo <= hi."""
    lo_hi = getattr(config, name)
    if (
        len(lo_hi) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in lo_hi)
        or not 0 < lo_hi[0] <= lo_hi[1] < math.inf
    ):
        raise ValueError(
            f"{type(config).__name__}.{name}: expected (lo, hi) with 0 < lo <= hi, finite, "
            f"got {lo_hi!r}"
        )


def scaling_factor(scaling_range: tuple[float, float], rng: np.random.Generator | None) -> float:
    """A factor drawn log-uniformly from ``scaling_range`` (exactly 1.0, no draw, for ``(1, 1)``)."""
    lo, hi = scaling_range
    if (lo, hi) == (1.0, 1.0):
        return 1.0
    return math.exp(rng.uniform(math.log(lo), math.log(hi)))


def stock_camera(
    scenario: str,
    *,
    scaling_range: tuple[float, float] = (1.0, 1.0),
    centering_jitter: float = 0.0,
    rng: np.random.Generator | None = None,
) -> StockCamera:
    """The stock camera of a `SCENARIOS` key, optionally drawn around the stock setting.

    Args:
        scenario: a key of `STOCK_ENV_IDS`.
        scaling_range: the scaling is the stock one times a factor drawn log-uniformly from this
            range (``(1, 1)``: the stock scaling exactly).
        centering_jitter: each centering coordinate moves by up to this much (uniform), kept in
            [0.1, 0.9].
        rng: the draws' generator (needed unless both ranges are trivial).
    """
    try:
        env_id = STOCK_ENV_IDS[scenario]
    except KeyError:
        raise ValueError(
            f"stock_camera: no stock env for scenario {scenario!r}; expected one of "
            f"{sorted(STOCK_ENV_IDS)}"
        ) from None
    d = _stock_defaults(env_id)
    scaling = float(d["scaling"])
    centre = [float(v) for v in d["centering_position"]]
    scaling *= scaling_factor(scaling_range, rng)
    if centering_jitter:
        centre = [float(np.clip(v + rng.uniform(-1, 1) * centering_jitter, 0.1, 0.9))
                  for v in centre]  # fmt: skip
    return StockCamera(
        env_id=env_id,
        screen_width=int(d["screen_width"]),
        screen_height=int(d["screen_height"]),
        scaling=round(scaling, 4),
        centering_position=(round(centre[0], 4), round(centre[1], 4)),
    )


def draw_frame(u, viewer, vehicle=None) -> np.ndarray:
    """Draw highway-env env ``u`` (unwrapped) with ``viewer`` centred on ``vehicle``.

    Crashed actors keep their colours, pedestrians are purple dots, auto-render stays off.

    Returns:
        (H, W, 3) uint8 RGB, the viewer's screen size.
    """
    if os.environ.get("SDL_VIDEODRIVER") == "dummy":
        raise RuntimeError(
            "SDL_VIDEODRIVER=dummy renders all-black frames in highway-env; "
            "set SDL_VIDEODRIVER=offscreen before importing pygame"
        )
    import pygame  # imported once the SDL driver is set (by vlaad_plugin.sim.env)

    viewer.observer_vehicle = vehicle
    road = u.road
    actors = list(road.vehicles) + list(road.objects)
    crashed = [a.crashed for a in actors]
    for a in actors:
        a.crashed = False
    try:
        road_drawing.display(viewer)  # viewer.display(), pixel for pixel, off-frame lines skipped
    finally:
        for a, c in zip(actors, crashed, strict=True):
            a.crashed = c
    surface = viewer.sim_surface
    radius = max(1, surface.pix(0.8))
    for obj in road.objects:
        if isinstance(obj, Pedestrian) and surface.is_visible(obj.position):
            pygame.draw.circle(surface, PEDESTRIAN_COLOR, surface.pos2pix(*obj.position), radius)
    u.enable_auto_render = False  # display() must never leave per-substep redraws on
    return np.ascontiguousarray(viewer.get_image())  # (H, W, 3)


def render_camera(env, camera: StockCamera, *, vehicle=None) -> np.ndarray:
    """Film a `make_env` env (or an unwrapped highway-env env) with a `StockCamera`.

    The camera's viewer is kept on the env (one per setting) beside the env's own.

    Returns:
        (screen_height, screen_width, 3) uint8 RGB.
    """
    from highway_env.envs.common.graphics import EnvViewer

    u = env.unwrapped if hasattr(env, "unwrapped") else env
    viewers = u.__dict__.setdefault("vlaad_camera_viewers", {})
    key = (camera.screen_width, camera.screen_height, camera.scaling, camera.centering_position)
    if key not in viewers:
        viewers[key] = EnvViewer(u, config=camera.viewer_config(u.config))
    return draw_frame(u, viewers[key], vehicle)
