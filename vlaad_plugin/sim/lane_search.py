"""The closest lane to a position, found without measuring every lane: same answer, faster.

Every vehicle asks highway-env's `RoadNetwork.get_closest_lane_index` for its lane at every
simulation step, and the stock method measures the distance to every lane of the network (32 in
a roundabout, 20 at an intersection). `IndexedRoadNetwork` returns the same index: it first bounds
each lane's distance from below with a few array operations (the Euclidean distance to a
straight lane's segment, to a sine lane's centre segment minus its amplitude, to a circular lane's
circle), then measures lanes with the stock `distance_with_heading`, nearest bound first, until
the next bound exceeds the best distance measured. Among equal distances the first lane in the
network's order wins, as in the stock method. Networks with few lanes, non-finite inputs and lanes
of other classes fall back to (or are always measured by) the stock code. The lane table is built
once per network: lanes are added through `add_lane` (which drops it), as highway-env builds its
roads, not by editing ``graph`` in place.

Why the bounds hold: highway-env's lane distance is ``|lateral| + (how far s lies outside
[0, length])`` plus a heading term >= 0, and ``|a| + |b| >= sqrt(a^2 + b^2)``.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

__all__ = ["IndexedRoadNetwork", "LaneTable", "index_network", "lane_table"]

_MIN_LANES = 12  # below this the stock searches are as fast
_SLACK = 1e-6  # m: bounds are lowered by this, far above the rounding of either computation


class IndexedRoadNetwork(RoadNetwork):
    """`RoadNetwork` whose `get_closest_lane_index` skips lanes that cannot be the closest."""

    def get_closest_lane_index(self, position, heading=None):
        table = lane_table(self)
        if not table.large or not _finite(position, heading):
            return super().get_closest_lane_index(position, heading)
        p = np.asarray(position, dtype=np.float64)[None]  # (1, 2)
        bounds = np.maximum(table.axis_distance(p)[0] - table.wave, 0.0) - _SLACK  # (K,)
        best, chosen = math.inf, None
        for k in np.argsort(bounds, kind="stable"):
            if bounds[k] > best:
                break
            d = table.lanes[k].distance_with_heading(position, heading)
            if chosen is None or d < best or (d == best and k < chosen):
                best, chosen = d, int(k)
        return table.indexes[chosen]

    def add_lane(self, _from, _to, lane) -> None:
        self.__dict__.pop("vlaad_lane_table", None)
        super().add_lane(_from, _to, lane)


def index_network(network: RoadNetwork) -> RoadNetwork:
    """Switch a stock `RoadNetwork` to `IndexedRoadNetwork` in place (same graph, same answers)."""
    if type(network) is RoadNetwork:
        network.__class__ = IndexedRoadNetwork
    return network


class LaneTable:
    """A network's lanes in graph order, with their geometry as arrays.

    Attributes:
        lanes, indexes: the lanes and their ``(from, to, id)``, in ``network.graph``'s order.
        column: ``(from, to, id) -> k`` (by index, not object, so a deep copy's table holds).
        wave: (K,) a sine lane's amplitude, else 0.
        large: whether the network has enough lanes (>= 12: roundabouts, intersections) for the
            bounds to cost less than the stock searches they shorten (measured on this project's
            scenarios: `benchmarks/bench_sim_speed.py`).
    """

    def __init__(self, network: RoadNetwork) -> None:
        self.lanes, self.indexes = [], []
        for _from, to_dict in network.graph.items():
            for _to, group in to_dict.items():
                for _id, lane in enumerate(group):
                    self.lanes.append(lane)
                    self.indexes.append((_from, _to, _id))
        self.column = {index: k for k, index in enumerate(self.indexes)}
        k = len(self.lanes)
        names = ("x", "y", "ux", "uy", "length", "radius", "half", "wave", "reach")
        g = {name: np.zeros(k) for name in names}
        g["segment"], g["circle"] = np.zeros(k, bool), np.zeros(k, bool)
        for i, lane in enumerate(self.lanes):
            g["half"][i] = lane.width / 2 + 1.0  # `on_lane(margin=1)`'s lateral limit
            if type(lane) in (StraightLane, SineLane):
                g["segment"][i] = True
                g["x"][i], g["y"][i] = lane.start
                g["ux"][i], g["uy"][i] = lane.direction
                g["length"][i] = lane.length
                g["reach"][i] = lane.VEHICLE_LENGTH
                g["wave"][i] = abs(lane.amplitude) if type(lane) is SineLane else 0.0
            elif type(lane) is CircularLane:
                g["circle"][i] = True
                g["x"][i], g["y"][i] = lane.center
                g["radius"][i] = lane.radius
        self._g = g
        self._sub: dict[tuple[int, ...], dict[str, np.ndarray]] = {}
        self.wave = g["wave"]
        self.large = k >= _MIN_LANES

    def _columns(self, columns) -> dict[str, np.ndarray]:
        """The geometry arrays of ``columns`` (a slice: all; a list: cached per tuple)."""
        if isinstance(columns, slice):
            return self._g
        key = tuple(columns)
        if key not in self._sub:
            self._sub[key] = {name: v[list(key)] for name, v in self._g.items()}
        return self._sub[key]

    def _local(self, points: np.ndarray, columns):
        """``(s, lat, r, geometry)``, (P, K') each: along and across each straight lane's axis,
        and the distance to each circular lane's centre."""
        g = self._columns(columns)
        dx = points[:, :1] - g["x"][None]  # (P, K')
        dy = points[:, 1:] - g["y"][None]
        s = dx * g["ux"] + dy * g["uy"]
        lat = dy * g["ux"] - dx * g["uy"]
        return s, lat, np.sqrt(dx * dx + dy * dy), g

    def axis_distance(self, points: np.ndarray, columns=slice(None)) -> np.ndarray:
        """(P, K') distances from ``points`` (P, 2) to each lane's axis: the segment from start
        to end of a straight or sine lane, the circle of a circular lane; 0 for other classes."""
        s, lat, r, g = self._local(points, columns)
        out = np.maximum(np.maximum(s - g["length"], -s), 0.0)
        to_segment = np.sqrt(lat * lat + out * out)
        to_circle = np.abs(r - g["radius"])
        return np.where(g["segment"], to_segment, np.where(g["circle"], to_circle, 0.0))

    def maybe_on_lane(self, points: np.ndarray, columns=slice(None)) -> np.ndarray:
        """(P, K') False only where ``lane.on_lane(point, margin=1)`` is surely False: the point
        lies farther across than ``width / 2 + 1`` (+ the sine's amplitude), or more than
        ``VEHICLE_LENGTH`` before or past a straight lane (1e-6 m slack); True for other classes."""
        s, lat, r, g = self._local(points, columns)
        eps, reach = 1e-6, g["reach"]
        on_segment = (
            (np.abs(lat) <= g["half"] + g["wave"] + eps)
            & (s >= -reach - eps)
            & (s <= g["length"] + reach + eps)
        )
        on_circle = np.abs(r - g["radius"]) <= g["half"] + eps
        maybe = np.where(g["segment"], on_segment, np.where(g["circle"], on_circle, True))
        return maybe | ~np.isfinite(points).all(axis=1)[:, None]


def lane_table(network: RoadNetwork) -> LaneTable:
    """The network's `LaneTable`, built once (`IndexedRoadNetwork.add_lane` drops it) and
    rebuilt if the graph gains a node."""
    cached = network.__dict__.get("vlaad_lane_table")
    if cached is not None and cached[0] == len(network.graph):
        return cached[1]
    table = LaneTable(network)
    network.__dict__["vlaad_lane_table"] = (len(network.graph), table)
    return table


def _finite(position, heading) -> bool:
    p = np.asarray(position, dtype=np.float64)
    return bool(np.isfinite(p).all()) and (heading is None or math.isfinite(float(heading)))
