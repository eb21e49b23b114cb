"""What the simulator hands to a driving policy: rates, sensor arrays and the waypoint format.

These constants are the contract between the driving proxy (`tokenbench.sim`), the recorded
episodes (`tokenbench.sim.dataset`) and any policy (the expert, or the MLLM agent). The simulator
knows nothing of models; a model only ever sees the arrays described here, never privileged state.
"""

from __future__ import annotations

from dataclasses import dataclass

POLICY_HZ = 10  # policy (and sensor) steps per simulated second
SIM_HZ = 20  # physics rate; must be a multiple of POLICY_HZ (highway-env runs sim//policy substeps)

# Future waypoints a policy returns: WAYPOINTS points, WAYPOINT_DT seconds apart, in the ego frame
# (x forward, y left, metres), as a float32 array [WAYPOINTS, 2].
WAYPOINTS = 10
WAYPOINT_DT = 0.25


@dataclass(frozen=True)
class SensorSpec:
    """Per-frame sensor arrays (see the sim README section for the exact rendering)."""

    rgb_shape: tuple[int, int, int] = (128, 128, 3)  # uint8 HWC, ego-centred top-down render
    bev_shape: tuple[int, int, int] = (3, 64, 64)  # uint8 CHW {0, 255}: vehicles, drivable, markings
    bev_metres_per_pixel: float = 1.0  # ego-aligned: x forward is "up" in the raster


SENSORS = SensorSpec()
