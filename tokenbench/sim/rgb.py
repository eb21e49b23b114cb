"""Ego-centred top-down RGB frames from highway-env's own offscreen renderer.

`RGBCamera(env)()` returns a uint8 [H, W, 3] frame (spec.SENSORS.rgb_shape), 2 px/m, world-aligned,
centred on the ego, which `EgoVehicle` draws green. Two highway-env behaviours are handled here:

- hidden renders (simulator-notes §6.5): `env.render()` sets `enable_auto_render`, after which the
  next `env.step` re-renders every intermediate substep; the camera clears the flag after each call;
- cost: `RoadGraphics.display` draws the stripes of *every* lane of the network each frame (a
  roundabout frame cost 7.5-11.5 ms at 128 px, mostly stripes nowhere near the view). The camera hands
  the renderer a view of the network holding only lanes whose bounding box meets the field of view.
  A lane outside the view draws no visible pixel (its stripes are laid out around the view's
  projection onto the lane, clipped to the lane), so the frame is unchanged; a test checks that.

The frame needs the offscreen SDL driver (`compat.ensure_offscreen_rendering`); `dummy` gives black.
"""

from __future__ import annotations

import numpy as np

from .spec import SENSORS

_VIEW_MARGIN_M = 6.0


class _NetworkView:
    """Just enough of a RoadNetwork for `RoadGraphics.display`: it iterates `graph` and, from
    highway-env 1.12.2, skips the lanes listed in `reversed_lane_indices` (the second copy of a
    two-way lane). The view keeps only lanes to draw, so that set is empty here; `lane_boxes` has
    already dropped the reversed copies, by their index in the full network."""

    def __init__(self, graph: dict):
        self.graph = graph
        self.reversed_lane_indices: set = set()


def lane_boxes(network) -> list[tuple[str, str, object, np.ndarray]]:
    """(from, to, lane, [xmin, ymin, xmax, ymax]) for every lane the renderer draws, padded by half
    its width. Reversed copies of two-way lanes (highway-env >= 1.12.2 does not draw them) are left out."""
    reversed_lanes = getattr(network, "reversed_lane_indices", set())
    boxes = []
    for _from, to_dict in network.graph.items():
        for _to, lanes in to_dict.items():
            for i, lane in enumerate(lanes):
                if (_from, _to, i) in reversed_lanes:
                    continue
                ss = np.linspace(0.0, lane.length, max(2, int(lane.length // 2.0) + 2))
                pts = np.array([lane.position(float(s), 0.0) for s in ss])
                pad = lane.width_at(0.0) / 2 + 1.0
                boxes.append((_from, _to, lane, np.array([pts[:, 0].min() - pad, pts[:, 1].min() - pad,
                                                          pts[:, 0].max() + pad, pts[:, 1].max() + pad])))
    return boxes


class RGBCamera:
    def __init__(self, env, cull: bool = True):
        self.env = env.unwrapped
        self.cull = cull
        self._boxes = lane_boxes(self.env.road.network) if cull else []
        h, w, _ = SENSORS.rgb_shape
        self._half = np.array([w, h]) * SENSORS.rgb_metres_per_pixel / 2 + _VIEW_MARGIN_M

    def _visible_graph(self, centre: np.ndarray) -> dict:
        lo, hi = centre - self._half, centre + self._half
        graph: dict = {}
        for _from, _to, lane, box in self._boxes:
            if box[0] <= hi[0] and box[2] >= lo[0] and box[1] <= hi[1] and box[3] >= lo[1]:
                graph.setdefault(_from, {}).setdefault(_to, []).append(lane)
        return graph

    def __call__(self) -> np.ndarray:
        env = self.env
        network = env.road.network
        if self.cull:
            env.road.network = _NetworkView(self._visible_graph(np.asarray(env.vehicle.position, float)))
        try:
            frame = env.render()
        finally:
            env.road.network = network
            env.enable_auto_render = False  # no hidden substep renders in the next step
        if frame is None or tuple(frame.shape) != SENSORS.rgb_shape:
            raise RuntimeError(f"highway-env rendered {None if frame is None else frame.shape}, "
                               f"expected {SENSORS.rgb_shape}")
        return np.ascontiguousarray(frame, dtype=np.uint8)
