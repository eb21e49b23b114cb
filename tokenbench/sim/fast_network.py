"""A drop-in `RoadNetwork` whose closest-lane query is vectorised over its straight lanes.

Every vehicle calls `RoadNetwork.get_closest_lane_index(position, heading)` after every substep
(`Vehicle.on_state_update`); highway-env loops over all lanes in Python, which was 40 % of a freeway
step in a profile (16 vehicles x 20 lanes x 2 substeps). This subclass computes the same weighted
distance as `AbstractLane.distance_with_heading` (|lateral| + distance beyond the ends + |heading
error|) for all `StraightLane`s at once with numpy and keeps highway-env's per-lane method for
curved lanes; the argmin runs over the lanes in the same graph order. Results can differ from the
original only in exact ties broken by the last floating-point bit.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork


class FastRoadNetwork(RoadNetwork):
    def __init__(self) -> None:
        super().__init__()
        self._cache = None

    @classmethod
    def from_network(cls, network: RoadNetwork) -> FastRoadNetwork:
        fast = cls()
        fast.graph = network.graph
        return fast

    def add_lane(self, _from: str, _to: str, lane) -> None:
        super().add_lane(_from, _to, lane)
        self._cache = None

    def _build_cache(self):
        indexes, lanes = [], []
        for _from, to_dict in self.graph.items():
            for _to, lane_list in to_dict.items():
                for _id, lane in enumerate(lane_list):
                    indexes.append((_from, _to, _id))
                    lanes.append(lane)
        straight = np.array([type(lane) is StraightLane for lane in lanes], dtype=bool)
        st = [lane for lane, is_s in zip(lanes, straight) if is_s]
        cache = {
            "indexes": indexes,
            "lanes": lanes,
            "straight": np.flatnonzero(straight),
            "curved": np.flatnonzero(~straight),
            "start": np.array([lane.start for lane in st], dtype=float).reshape(-1, 2),
            "dir": np.array([lane.direction for lane in st], dtype=float).reshape(-1, 2),
            "lat": np.array([lane.direction_lateral for lane in st], dtype=float).reshape(-1, 2),
            "length": np.array([lane.length for lane in st], dtype=float),
            "heading": np.array([lane.heading for lane in st], dtype=float),
        }
        self._cache = cache
        return cache

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None):
        cache = self._cache or self._build_cache()
        distances = np.empty(len(cache["lanes"]), dtype=float)
        if cache["straight"].size:
            delta = np.asarray(position, dtype=float)[None, :] - cache["start"]
            s = np.einsum("ij,ij->i", delta, cache["dir"])
            r = np.einsum("ij,ij->i", delta, cache["lat"])
            d = np.abs(r) + np.maximum(s - cache["length"], 0.0) + np.maximum(-s, 0.0)
            if heading is not None:
                d = d + np.abs(((heading - cache["heading"]) + np.pi) % (2 * np.pi) - np.pi)
            distances[cache["straight"]] = d
        for i in cache["curved"]:
            distances[i] = cache["lanes"][i].distance_with_heading(position, heading)
        return cache["indexes"][int(np.argmin(distances))]
