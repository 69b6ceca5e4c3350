"""highway-env scenarios for highway-Collide: dense traffic, pedestrians, infraction logs, frames.

```python
from vlaad_plugin.sim import SCENARIOS, make_env, render_frame

env = make_env("intersection", seed=0, frame_size=128, control_hz=20, simulation_hz=20)
obs, info = env.reset()
obs, reward, terminated, truncated, info = env.step(np.array([0.2, 0.0], np.float32))
frame = render_frame(env)          # (128, 128, 3) uint8, top-down, centred on the ego
stock = render_camera(env, stock_camera("intersection"))  # (600, 600, 3): highway-env's viewer
info["infractions"]                # infractions of this step (dicts; see CollideEnv)
env.infraction_log                 # every infraction since reset
```

Actions are (2,) float32 [acceleration, steering] in [-1, 1] (mapped to +-5 m/s^2 and +-45 deg),
one per controlled vehicle (a tuple when ``controlled_vehicles > 1``). The ego is drawn green,
traffic blue, obstacles yellow, pedestrians purple; crashed actors keep their colour (highway-env
paints them red, which would leak the label into the frames). Use ``observation="none"`` when
only frames are needed: highway-env's pandas-based kinematics observation costs most of a tick.

Control ticks run at ``control_hz`` (default 20, as TF++ and the RiskToken); dataset frames are
taken every ``control_hz / frame_hz`` ticks (4 Hz: every 5th tick). ``info["frame"]`` and each
infraction's ``frame`` are on that 4 Hz clock; ``tick`` is on the control clock.
"""

from vlaad_plugin.sim.actors import Pedestrian, UrbanIDMVehicle, actor_class, actor_id
from vlaad_plugin.sim.cameras import (
    CAMERAS,
    STOCK_ENV_IDS,
    StockCamera,
    render_camera,
    stock_camera,
)
from vlaad_plugin.sim.env import (
    EGO_COLOR,
    OBSERVATIONS,
    OTHER_COLOR,
    PEDESTRIAN_COLOR,
    CollideEnv,
    ego_frame,
    make_env,
    render_frame,
)
from vlaad_plugin.sim.scenarios import (
    SCENARIOS,
    ScenarioSpec,
    get_scenario,
    scenario_config_name,
)

__all__ = [
    "SCENARIOS",
    "ScenarioSpec",
    "get_scenario",
    "scenario_config_name",
    "make_env",
    "render_frame",
    "CAMERAS",
    "STOCK_ENV_IDS",
    "StockCamera",
    "stock_camera",
    "render_camera",
    "ego_frame",
    "CollideEnv",
    "OBSERVATIONS",
    "EGO_COLOR",
    "OTHER_COLOR",
    "PEDESTRIAN_COLOR",
    "Pedestrian",
    "UrbanIDMVehicle",
    "actor_class",
    "actor_id",
]
