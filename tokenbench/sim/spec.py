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
    """Per-frame sensor arrays (docs/sim.md "Sensors" gives the exact rendering).

    RGB: highway-env's own offscreen render, centred on the ego, world-aligned (not rotated with the
    ego), `rgb_metres_per_pixel` per pixel, so 128 px cover 64 m x 64 m. The ego is drawn green.

    BEV: a rasterised stand-in for a LiDAR bird's-eye view, ego-aligned: x forward is "up" (row
    index decreasing), y left is "left" (column index decreasing). The ego's reference point (its
    centre) is at pixel (row, col) = (`bev_ego_row`, `bev_ego_col`); at 1 m/px the pixel centres span
    48 m ahead to 15 m behind and 32 m left to 31 m right. Channels (uint8, 0 or 255):
    0 = other vehicles and obstacles (their rectangles), 1 = drivable area (every lane's surface),
    2 = lane markings (solid and dashed lines as highway-env draws them).
    """

    rgb_shape: tuple[int, int, int] = (128, 128, 3)  # uint8 HWC, ego-centred top-down render
    bev_shape: tuple[int, int, int] = (3, 64, 64)  # uint8 CHW {0, 255}: vehicles, drivable, markings
    bev_metres_per_pixel: float = 1.0  # ego-aligned: x forward is "up" in the raster
    rgb_metres_per_pixel: float = 0.5  # 128 px = 64 m field of view
    bev_ego_row: int = 48  # ego 3/4 down the raster: it sees more ahead than behind
    bev_ego_col: int = 32


SENSORS = SensorSpec()
