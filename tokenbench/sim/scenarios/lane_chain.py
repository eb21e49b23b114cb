"""Helpers for scenarios whose routes follow a chain of highway-env lanes (intersection, roundabout).

`reuse_env_road` builds a road network with a highway-env env's own `_make_road` code, without
creating (and resetting) the env; `extend_arm` adds straight road before/after a lane so routes can
be longer than the original map; `chain_lanes` picks, for a node path, the lane of each road that
continues the previous one (closest start), and `chain_pieces` samples them into path pieces.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from highway_env.road.lane import StraightLane

from ..fast_network import FastRoadNetwork
from ..route_path import PathPiece, lane_piece


def reuse_env_road(env_class, config: dict | None = None):
    """The network `env_class._make_road` builds (it only reads config flags and np_random)."""
    shim = SimpleNamespace(
        config={"show_trajectories": False, "neighbour_vehicles_connected_lanes": False, **(config or {})},
        np_random=np.random.default_rng(0),
    )
    env_class._make_road(shim)
    return FastRoadNetwork.from_network(shim.road.network)


def extend_arm(net, lane_index: tuple, length: float, *, before: bool, node: str,
               speed_limit: float | None = None) -> None:
    """Add a straight lane of `length` m continuing `lane_index` backwards (before) or forwards.

    `speed_limit` (default: the extended lane's) lets a long arm be an open road leading to the map.
    """
    if length <= 0:
        return
    lane = net.get_lane(lane_index)
    limit = lane.speed_limit if speed_limit is None else float(speed_limit)
    if before:
        start = lane.position(0.0, 0.0)
        direction = np.array([np.cos(lane.heading_at(0.0)), np.sin(lane.heading_at(0.0))])
        new = StraightLane(start - direction * length, start, width=lane.width_at(0.0),
                           line_types=list(lane.line_types), speed_limit=limit, priority=lane.priority)
        net.add_lane(node, lane_index[0], new)
    else:
        end = lane.position(lane.length, 0.0)
        direction = np.array([np.cos(lane.heading_at(lane.length)), np.sin(lane.heading_at(lane.length))])
        new = StraightLane(end, end + direction * length, width=lane.width_at(lane.length),
                           line_types=list(lane.line_types), speed_limit=limit, priority=lane.priority)
        net.add_lane(lane_index[1], node, new)


def chain_lanes(net, nodes: list[str], first_id: int = 0) -> list[tuple[str, str, int]]:
    """Lane indices along a node path; each road's lane is the one starting closest to the last end."""
    chain = [(nodes[0], nodes[1], first_id)]
    for a, b in zip(nodes[1:-1], nodes[2:]):
        prev = net.get_lane(chain[-1])
        end = prev.position(prev.length, 0.0)
        lanes = net.graph[a][b]
        best = min(range(len(lanes)), key=lambda i: float(np.linalg.norm(lanes[i].position(0.0, 0.0) - end)))
        chain.append((a, b, best))
    return chain


def chain_pieces(net, chain: list[tuple], s_first: float, s_last: float) -> list[PathPiece]:
    """Sample the chain from s_first on its first lane to s_last on its last lane."""
    pieces = []
    for i, index in enumerate(chain):
        lane = net.get_lane(index)
        s0 = s_first if i == 0 else 0.0
        s1 = s_last if i == len(chain) - 1 else lane.length
        if s1 <= s0:
            raise ValueError(f"lane {index}: empty route piece ({s0:.1f} -> {s1:.1f} m)")
        n_lanes = len(net.graph[index[0]][index[1]])
        # any parallel lane of the road counts as a route lane (CARLA only penalises leaving the road)
        lo = -index[2] * lane.width_at(s0)
        hi = (n_lanes - 1 - index[2]) * lane.width_at(s0)
        piece = lane_piece(lane, s0, s1, road_lo=lo, road_hi=hi)
        piece.ok_lo = np.minimum(piece.ok_lo, lo - 3.0)
        piece.ok_hi = np.maximum(piece.ok_hi, hi + 3.0)
        piece.lanes_left = np.full(len(piece), index[2])
        piece.lanes_right = np.full(len(piece), n_lanes - 1 - index[2])
        pieces.append(piece)
    return pieces


def lane_start_s(path, net, index: tuple) -> float:
    """Arc length along `path` of the start of lane `index` (projected)."""
    return path.project(net.get_lane(index).position(0.0, 0.0))[0]


def locate(net, lanes: list[tuple], distance: float) -> tuple[int, float]:
    """(index into `lanes`, longitudinal s) of the point `distance` metres along the lane sequence."""
    for k, index in enumerate(lanes):
        length = net.get_lane(index).length
        if distance <= length or k == len(lanes) - 1:
            return k, float(min(distance, length))
        distance -= length
    raise ValueError("empty lane sequence")
