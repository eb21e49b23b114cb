"""BEV raster: a numpy stand-in for a LiDAR bird's-eye view, rasterised from the road and vehicles.

Output: uint8 [3, 64, 64] in {0, 255} (spec.SENSORS.bev_shape), ego-aligned at 1 m/px, x forward =
up, y left = left, ego centre at pixel (48, 32) (spec.SENSORS.bev_ego_row / bev_ego_col):

    channel 0  other vehicles and road objects (obstacles): every pixel whose centre lies inside
               a vehicle's rectangle (highway-env LENGTH x WIDTH, 5 x 2 m)
    channel 1  drivable area: the surface of every lane of the network
    channel 2  lane markings: each lane side highway-env draws (solid, or dashed 3 m every 4.33 m,
               as `LaneGraphics.striped_line`), 1 m thick so 1 m sampling cannot miss them

The two road layers do not change during an episode, so `StaticRoadRaster` rasterises them once per
road network in the world frame at 0.5 m/px (cached by the caller); each frame then only gathers
4096 world points (nearest neighbour) and tests the vehicles' rectangles.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.graphics import LaneGraphics
from highway_env.road.lane import LineType, StraightLane

from .spec import SENSORS

WORLD_RES_M = 0.5
_MARGIN_M = 40.0
_S_STEP_M = 0.25


def _lane_frame(lane, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre points [n, 2] and right normals [n, 2] along a lane (vectorised for straight lanes)."""
    if isinstance(lane, StraightLane):
        centre = lane.start[None, :] + ss[:, None] * lane.direction[None, :]
        normal = np.repeat(lane.direction_lateral[None, :], ss.shape[0], axis=0)
        return centre, normal
    centre = np.array([lane.position(float(s), 0.0) for s in ss])
    right = np.array([lane.position(float(s), 1.0) for s in ss])
    return centre, right - centre


class StaticRoadRaster:
    """Drivable area and lane markings of a road network, in the world frame."""

    def __init__(self, network):
        pts_drive, pts_mark = [], []
        for lanes in (lanes for to_dict in network.graph.values() for lanes in to_dict.values()):
            for lane in lanes:
                n = max(2, int(np.ceil(lane.length / _S_STEP_M)) + 1)
                ss = np.linspace(0.0, lane.length, n)
                centre, normal = _lane_frame(lane, ss)
                width = lane.width_at(0.0)
                for lat in np.arange(-width / 2, width / 2 + 1e-6, _S_STEP_M):
                    pts_drive.append(centre + lat * normal)
                for side in (0, 1):
                    kind = lane.line_types[side]
                    if kind == LineType.NONE:
                        continue
                    keep = np.ones(n, bool)
                    if kind == LineType.STRIPED:
                        keep = np.mod(ss, LaneGraphics.STRIPE_SPACING) < LaneGraphics.STRIPE_LENGTH
                    base = (side - 0.5) * width
                    for dlat in (-0.5, 0.0, 0.5):
                        pts_mark.append((centre + (base + dlat) * normal)[keep])
        drive = np.concatenate(pts_drive)
        lo = drive.min(axis=0) - _MARGIN_M
        hi = drive.max(axis=0) + _MARGIN_M
        self.origin = lo
        self.shape = tuple(np.ceil((hi - lo) / WORLD_RES_M).astype(int))  # (nx, ny)
        self.drivable = self._mark(drive)
        self.markings = self._mark(np.concatenate(pts_mark)) if pts_mark else np.zeros(self.shape, bool)

    def _mark(self, points: np.ndarray) -> np.ndarray:
        grid = np.zeros(self.shape, dtype=bool)
        idx = np.floor((points - self.origin) / WORLD_RES_M).astype(int)
        ok = (idx[:, 0] >= 0) & (idx[:, 0] < self.shape[0]) & (idx[:, 1] >= 0) & (idx[:, 1] < self.shape[1])
        grid[idx[ok, 0], idx[ok, 1]] = True
        return grid

    def sample(self, layer: np.ndarray, world_xy: np.ndarray) -> np.ndarray:
        """Nearest-neighbour lookup of world points [..., 2]; outside the raster is False."""
        idx = np.floor((world_xy - self.origin) / WORLD_RES_M).astype(int)
        ok = ((idx[..., 0] >= 0) & (idx[..., 0] < self.shape[0])
              & (idx[..., 1] >= 0) & (idx[..., 1] < self.shape[1]))
        out = np.zeros(world_xy.shape[:-1], dtype=bool)
        out[ok] = layer[idx[ok][:, 0], idx[ok][:, 1]]
        return out


def ego_grid() -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame coordinates (x forward, y left), metres, of every BEV pixel centre: two [H, W] arrays."""
    _, h, w = SENSORS.bev_shape
    mpp = SENSORS.bev_metres_per_pixel
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return (SENSORS.bev_ego_row - rows) * mpp, (SENSORS.bev_ego_col - cols) * mpp


_GRID_X, _GRID_Y = ego_grid()


def pixel_world_positions(position: np.ndarray, heading: float) -> np.ndarray:
    """World positions [H, W, 2] of the BEV pixel centres for an ego pose (highway-env frame)."""
    c, s = np.cos(heading), np.sin(heading)
    # forward f = (c, s); left in highway-env's y-down frame l = (s, -c)
    wx = position[0] + _GRID_X * c + _GRID_Y * s
    wy = position[1] + _GRID_X * s - _GRID_Y * c
    return np.stack([wx, wy], axis=-1)


def vehicles_layer(world_xy: np.ndarray, boxes: list[tuple[np.ndarray, float, float, float]],
                   ego_position: np.ndarray | None = None, ego_heading: float = 0.0) -> np.ndarray:
    """Pixels whose centre lies inside any (centre, heading, length, width) rectangle.

    With the ego pose given, each rectangle is only tested on the window of pixels around it.
    """
    _, h, w = SENSORS.bev_shape
    out = np.zeros(world_xy.shape[:-1], dtype=bool)
    mpp = SENSORS.bev_metres_per_pixel
    for centre, heading, length, width in boxes:
        rows, cols = slice(None), slice(None)
        if ego_position is not None:
            d = centre - ego_position
            c, s = np.cos(ego_heading), np.sin(ego_heading)
            x_fwd, y_left = d[0] * c + d[1] * s, d[0] * s - d[1] * c
            r = SENSORS.bev_ego_row - x_fwd / mpp
            q = SENSORS.bev_ego_col - y_left / mpp
            reach = 0.5 * np.hypot(length, width) / mpp + 1.0
            r0, r1 = int(max(0, np.floor(r - reach))), int(min(h, np.ceil(r + reach) + 1))
            c0, c1 = int(max(0, np.floor(q - reach))), int(min(w, np.ceil(q + reach) + 1))
            if r0 >= r1 or c0 >= c1:
                continue
            rows, cols = slice(r0, r1), slice(c0, c1)
        d = world_xy[rows, cols] - centre
        along = d[..., 0] * np.cos(heading) + d[..., 1] * np.sin(heading)
        across = -d[..., 0] * np.sin(heading) + d[..., 1] * np.cos(heading)
        out[rows, cols] |= (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    return out


class BEVSensor:
    """Per-frame BEV for one env; the static road raster can be shared between envs on the same map."""

    RANGE_M = 80.0  # vehicles farther than this from the ego cannot reach the raster

    def __init__(self, env, static: StaticRoadRaster | None = None):
        self.env = env.unwrapped
        self.static = static or StaticRoadRaster(self.env.road.network)

    def __call__(self) -> np.ndarray:
        env = self.env
        ego = env.vehicle
        world = pixel_world_positions(np.asarray(ego.position, float), float(ego.heading))
        boxes = []
        for other in list(env.road.vehicles) + list(env.road.objects):
            if other is ego or np.linalg.norm(other.position - ego.position) > self.RANGE_M:
                continue
            boxes.append((np.asarray(other.position, float), float(other.heading), float(other.LENGTH),
                          float(other.WIDTH)))
        bev = np.zeros(SENSORS.bev_shape, dtype=np.uint8)
        bev[0][vehicles_layer(world, boxes, np.asarray(ego.position, float), float(ego.heading))] = 255
        bev[1][self.static.sample(self.static.drivable, world)] = 255
        bev[2][self.static.sample(self.static.markings, world)] = 255
        return bev
