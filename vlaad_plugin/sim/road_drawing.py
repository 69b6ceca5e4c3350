"""Road markings drawn only where the frame can show them: highway-env's frames, faster.

highway-env's viewer (`EnvViewer.display`) redraws the lane markings of the whole road network
every frame: for each lane and side about ``2 (W + H) / (4.33 m × scaling)`` stripes around the
camera, each one two `lane.position` calls and a `pygame.draw.line`, whether or not it lands in
the frame. On this project's 128 px frames most of those lines fall outside it, and computing
their end points is most of a frame's drawing time. `display` draws the same frame with the same
`pygame.draw.line` calls, in the same order, minus those that provably touch no pixel of the
surface, so its frames equal highway-env's pixel for pixel
(``tests/test_road_drawing.py`` checks it over random scenes, ticks and cameras).

Why a skipped stripe is invisible: a stripe is the chord from ``P(a, lat)`` to ``P(b, lat)`` along
a lane. Where ``|dP/ds| <= L`` (1 on a straight lane, ``|r'| / r`` on a circular one,
``sqrt(1 + (A w)^2)`` on a sine lane), both end points, and so the whole chord, lie within
``L (b - a) / 2`` of ``P((a + b) / 2, lat)``. A stripe whose disc stays more than a few pixels
away from the surface's world rectangle (the line's width, rounding of the end points to pixels)
draws nothing on it. Lanes of any other class are drawn by highway-env as they are.
"""

from __future__ import annotations

import numpy as np
import pygame
from highway_env.road.graphics import LaneGraphics, RoadGraphics
from highway_env.road.lane import CircularLane, LineType, SineLane, StraightLane
from highway_env.vehicle.graphics import VehicleGraphics

__all__ = ["display", "draw_road"]

_MARGIN_PX = 4  # beyond a line's width: end points rounded to pixels (< 1 px), thick-line caps
_MARGIN_M = 0.5  # and half a metre more, far above any float rounding


def display(viewer) -> None:
    """What ``viewer.display()`` draws on ``viewer.sim_surface``, with `draw_road` for the road.

    Only an offscreen viewer with no agent display and no image saving takes this path (every
    frame this project renders); any other viewer is drawn by ``viewer.display()`` itself.
    """
    # highway_env.envs imports every env module: load it when a frame is drawn, not on import.
    from highway_env.envs.common.graphics import EnvViewer, ObservationGraphics

    if not viewer.enabled:
        return
    if not viewer.offscreen or EnvViewer.agent_display or viewer.SAVE_IMAGES:
        viewer.display()
        return
    env, surface = viewer.env, viewer.sim_surface
    surface.move_display_window_to(viewer.window_position())
    draw_road(env.road, surface)
    if viewer.vehicle_trajectory:
        VehicleGraphics.display_trajectory(viewer.vehicle_trajectory, surface, offscreen=True)
    RoadGraphics.display_road_objects(env.road, surface, offscreen=True)
    RoadGraphics.display_traffic(
        env.road,
        surface,
        simulation_frequency=env.config["simulation_frequency"],
        offscreen=True,
    )
    ObservationGraphics.display(env.observation_type, surface)


def draw_road(road, surface) -> None:
    """``RoadGraphics.display(road, surface)`` without the lines that fall outside ``surface``."""
    surface.fill(surface.GREY)
    view = _world_view(surface)
    for ends in road.network.graph.values():
        for lanes in ends.values():
            for lane in lanes:
                if type(lane) in (StraightLane, SineLane, CircularLane):
                    if _lane_seen(lane, view):
                        _draw_lane(lane, surface, view)
                else:
                    LaneGraphics.display(lane, surface)


def _world_view(surface) -> tuple[float, float, float, float, float]:
    """``(x0, y0, x1, y1, margin)``: the surface's world rectangle and the margin (m) past it
    within which a line may still colour one of its pixels."""
    scale = float(surface.scaling)
    x0, y0 = (float(v) for v in surface.origin)
    width_px = max(surface.pix(LaneGraphics.STRIPE_WIDTH), 1)
    margin = (width_px + _MARGIN_PX) / scale + _MARGIN_M
    return x0, y0, x0 + surface.get_width() / scale, y0 + surface.get_height() / scale, margin


def _lane_seen(lane, view) -> bool:
    """Whether a box holding the whole lane and its markings meets the view (with the margin)."""
    x0, y0, x1, y1, margin = view
    if type(lane) is CircularLane:
        reach = lane.radius + lane.width + margin
        (cx, cy), (hx, hy) = lane.center, (reach, reach)
    else:
        wave = abs(lane.amplitude) if type(lane) is SineLane else 0.0
        reach = lane.width + wave + margin
        cx, cy = (lane.start + lane.end) / 2
        hx = abs(lane.end[0] - lane.start[0]) / 2 + reach
        hy = abs(lane.end[1] - lane.start[1]) / 2 + reach
    return cx + hx >= x0 and cx - hx <= x1 and cy + hy >= y0 and cy - hy <= y1


def _stripe_spans(lane, surface, side: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``(starts, ends)`` (clipped to the lane) of one side's marking, as highway-env's
    `LaneGraphics` computes them; None for a side without a marking."""
    spacing, length = LaneGraphics.STRIPE_SPACING, LaneGraphics.STRIPE_LENGTH
    count = int(2 * (surface.get_height() + surface.get_width()) / (spacing * surface.scaling))
    s_origin, _ = lane.local_coordinates(surface.origin)
    s0 = (int(s_origin) // spacing - count // 2) * spacing
    kind = lane.line_types[side]
    if kind == LineType.STRIPED:
        starts = s0 + np.arange(count) * spacing
        ends = s0 + np.arange(count) * spacing + length
    elif kind == LineType.CONTINUOUS:
        starts = s0 + np.arange(count) * spacing
        ends = s0 + np.arange(count) * spacing + spacing
    elif kind == LineType.CONTINUOUS_LINE:
        starts = np.array([s0 + 0 * spacing])
        ends = np.array([s0 + count * spacing + length])
    else:
        return None
    return np.clip(starts, 0, lane.length), np.clip(ends, 0, lane.length)


def _stripe_discs(lane, mid: np.ndarray, half: np.ndarray, lat: float):
    """``(cx, cy, radius)`` of discs holding each stripe: centred at ``P(mid, lat)``, radius
    ``|dP/ds|`` bound times the half-length. ``mid``, ``half``: (K,)."""
    if type(lane) is CircularLane:
        phi = lane.direction * mid / lane.radius + lane.start_phase  # (K,)
        r = lane.radius - lat * lane.direction
        cx = lane.center[0] + r * np.cos(phi)
        cy = lane.center[1] + r * np.sin(phi)
        return cx, cy, abs(r) / lane.radius * half
    offset = np.full_like(mid, lat)
    slope = 1.0
    if type(lane) is SineLane:
        offset = lat + lane.amplitude * np.sin(lane.pulsation * mid + lane.phase)
        slope = float(np.hypot(1.0, lane.amplitude * lane.pulsation))
    cx = lane.start[0] + mid * lane.direction[0] + offset * lane.direction_lateral[0]
    cy = lane.start[1] + mid * lane.direction[1] + offset * lane.direction_lateral[1]
    return cx, cy, slope * half


def _draw_lane(lane, surface, view) -> None:
    """One lane's markings (a straight, sine or circular lane: constant width), visible ones only."""
    x0, y0, x1, y1, margin = view
    line_width = max(surface.pix(LaneGraphics.STRIPE_WIDTH), 1)
    for side in range(2):
        spans = _stripe_spans(lane, surface, side)
        if spans is None:
            continue
        starts, ends = spans  # (K,) each
        lat = (side - 0.5) * lane.width_at(0.0)
        cx, cy, radius = _stripe_discs(lane, (starts + ends) / 2, (ends - starts) / 2, lat)
        dx = np.maximum(np.maximum(x0 - cx, cx - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - cy, cy - y1), 0.0)
        seen = np.hypot(dx, dy) <= radius + margin
        drawn = np.abs(starts - ends) > 0.5 * LaneGraphics.STRIPE_LENGTH
        for k in np.flatnonzero(seen & drawn):
            pygame.draw.line(
                surface,
                surface.WHITE,
                surface.vec2pix(lane.position(starts[k], lat)),
                surface.vec2pix(lane.position(ends[k], lat)),
                line_width,
            )
