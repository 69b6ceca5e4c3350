"""The scenario catalogue: highway-env environments configured for dense, interactive traffic.

Each scenario has a few *variants* (traffic density, lanes, pedestrians, obstacles). A scenario
configuration is ``(scenario, variant)``, named ``"<scenario>/v<variant>"``; dataset splits hold out
whole configurations (the analogue of CARLA's Town 12 vs Town 13), never single clips.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from vlaad_plugin._checks import check_number
from vlaad_plugin.strict import StrictConfig, check_bool

__all__ = ["ScenarioSpec", "SCENARIOS", "get_scenario", "scenario_config_name"]


@dataclass(frozen=True)
class ScenarioSpec(StrictConfig):
    """One scenario type.

    Attributes:
        name: catalogue key.
        env_id: the highway-env gymnasium id it builds on.
        env_class: ``"module:Class"`` to build instead of the id's entry point (a subclass).
        description: one line for dataset cards and captions.
        base_config: highway-env config applied to every variant.
        variants: per-variant overrides; keys are highway-env config keys, plus our own
            ``pedestrians`` (walkers per crossing), ``obstacles`` (stalled objects blocking lanes)
            and ``ego_on_ramp`` (merge: start the ego on the ramp that ends in an obstacle).
        crossings: lanes ``(from, to, index)`` that get a pedestrian crossing near their end
            (``crossing_offset`` metres before it).
        ego_destinations: route targets drawn for the ego (None: follow the road).
        view_m: metres shown across a rendered frame.
        duration_s: default episode length.
        spawn_per_s: the env spawns a vehicle with probability ``spawn_probability`` per step;
            when True that probability is a per-second rate, rescaled to the control rate.
        road_type: a short road description used in captions.
    """

    name: str
    env_id: str
    description: str
    env_class: str | None = None
    base_config: dict = field(default_factory=dict)
    variants: tuple = ({},)
    crossings: tuple = ()
    crossing_offset: float = 6.0
    ego_destinations: tuple | None = None
    view_m: float = 60.0
    duration_s: float = 40.0
    spawn_per_s: bool = False
    road_type: str = "road"

    def __post_init__(self) -> None:
        if not self.variants:
            raise ValueError(f"scenario {self.name!r}: expected at least one variant, got none")
        # Types kept (int stays int): duration_s reaches highway-env's config and the clip logs.
        check_number(self, "view_m", minimum=0.0, inclusive=False)
        check_number(self, "duration_s", minimum=0.0, inclusive=False)
        check_bool(self, "spawn_per_s")
        object.__setattr__(self, "base_config", MappingProxyType(dict(self.base_config)))
        object.__setattr__(
            self, "variants", tuple(MappingProxyType(dict(v)) for v in self.variants)
        )

    def variant(self, index: int) -> dict[str, Any]:
        """The merged overrides of one variant (base config, then the variant's keys)."""
        if isinstance(index, bool) or not isinstance(index, int):
            raise TypeError(f"variant: expected an int, got {type(index).__name__}")
        if not 0 <= index < len(self.variants):
            raise ValueError(
                f"scenario {self.name!r}: variant expected in [0, {len(self.variants) - 1}], "
                f"got {index}"
            )
        out = dict(self.base_config)
        out.update(self.variants[index])
        return out


_INTERSECTION_CROSSINGS = tuple((f"o{i}", f"ir{i}", 0) for i in range(4))
_ROUNDABOUT_CROSSINGS = (("ser", "ses", 0), ("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0))

SCENARIOS: MappingProxyType[str, ScenarioSpec] = MappingProxyType(
    {
        s.name: s
        for s in (
            ScenarioSpec(
                name="highway",
                env_id="highway-v0",
                description="dense multi-lane motorway traffic with lane changes",
                base_config={"vehicles_count": 22, "ego_spacing": 1.5},
                variants=(
                    {"lanes_count": 3, "vehicles_density": 1.6},
                    {"lanes_count": 4, "vehicles_density": 1.4, "vehicles_count": 26},
                    {"lanes_count": 3, "vehicles_density": 2.0},
                    {"lanes_count": 2, "vehicles_density": 1.8, "vehicles_count": 18},
                ),
                view_m=70.0,
                road_type="motorway",
            ),
            ScenarioSpec(
                name="highway-blocked",
                env_id="highway-v0",
                description="motorway with stalled objects blocking lanes ahead",
                base_config={"vehicles_count": 18, "ego_spacing": 1.5},
                variants=(
                    {"lanes_count": 3, "vehicles_density": 1.4, "obstacles": 2},
                    {"lanes_count": 3, "vehicles_density": 1.8, "obstacles": 3},
                    {"lanes_count": 4, "vehicles_density": 1.4, "obstacles": 3},
                    {"lanes_count": 2, "vehicles_density": 1.5, "obstacles": 2},
                ),
                view_m=70.0,
                road_type="motorway",
            ),
            ScenarioSpec(
                name="merge",
                env_id="merge-generic-v0",
                description="motorway with an on-ramp that ends in a barrier",
                env_class="vlaad_plugin.sim.actors:ContinuousMergeGenericEnv",
                base_config={"lanes_count": 2, "neighbour_vehicles_connected_lanes": True},
                variants=(
                    {"vehicles_count": 8, "ego_on_ramp": True},
                    {"vehicles_count": 10, "ego_on_ramp": False},
                    {"vehicles_count": 12, "ego_on_ramp": True, "lanes_count": 3},
                    {"vehicles_count": 9, "ego_on_ramp": True},
                ),
                view_m=70.0,
                duration_s=30.0,
                road_type="motorway on-ramp",
            ),
            ScenarioSpec(
                name="roundabout",
                env_id="roundabout-generic-v0",
                description="two-lane roundabout with entering traffic and crossing pedestrians",
                env_class="vlaad_plugin.sim.actors:ContinuousRoundaboutGenericEnv",
                base_config={"roundabout_lanes": 2, "neighbour_vehicles_connected_lanes": True},
                variants=(
                    {"vehicles_count": 10, "roundabout_radius": 20, "pedestrians": 1},
                    {"vehicles_count": 14, "roundabout_radius": 24, "pedestrians": 1},
                    {"vehicles_count": 12, "roundabout_radius": 20, "pedestrians": 2},
                    {"vehicles_count": 8, "roundabout_radius": 18, "pedestrians": 2},
                ),
                crossings=_ROUNDABOUT_CROSSINGS,
                ego_destinations=("nxs", "exs", "wxs"),
                view_m=60.0,
                duration_s=25.0,
                road_type="roundabout",
            ),
            ScenarioSpec(
                name="intersection",
                env_id="intersection-v0",
                description="unsignalised four-way crossing with turning traffic and pedestrians",
                base_config={
                    "other_vehicles_type": "vlaad_plugin.sim.actors.UrbanIDMVehicle",
                    "neighbour_vehicles_connected_lanes": True,
                },
                variants=(
                    {"initial_vehicle_count": 10, "spawn_probability": 0.6, "pedestrians": 1},
                    {"initial_vehicle_count": 12, "spawn_probability": 0.8, "pedestrians": 1},
                    {"initial_vehicle_count": 8, "spawn_probability": 0.7, "pedestrians": 2},
                    {"initial_vehicle_count": 14, "spawn_probability": 0.9, "pedestrians": 1},
                ),
                crossings=_INTERSECTION_CROSSINGS,
                ego_destinations=("o1", "o2", "o3"),
                view_m=60.0,
                duration_s=20.0,
                spawn_per_s=True,
                road_type="intersection",
            ),
        )
    }
)


def get_scenario(name: str) -> ScenarioSpec:
    """Look a scenario up by name; a miss lists the valid names."""
    if not isinstance(name, str):
        raise TypeError(f"scenario: expected a name (str), got {type(name).__name__}")
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}"
        ) from None


def scenario_config_name(scenario: str, variant: int) -> str:
    """The name of a scenario configuration, the unit of the train/val split."""
    get_scenario(scenario).variant(variant)  # validates both
    return f"{scenario}/v{variant}"
