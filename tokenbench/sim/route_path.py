"""A route as an arc-length-parametrised polyline through highway-env lanes.

A route is the planned path of the ego: the centre lines of the lanes it should drive (lane changes
included, as smooth transitions), sampled about every `SAMPLE_M` metres. Consecutive lanes of the
highway-env graph do not always touch (the roundabout's ring lanes end ~5.6 m from its exit
SineLanes, simulator-notes §6.6), so `join_pieces` bridges every gap with straight samples; `s` is
then a true arc length, and waypoint spacing along it gives the right speed.

Arrays (K samples), all float64:

    xy          [K, 2]  world position (highway-env frame: x right, y down on screen)
    s           [K]     arc length from the route start, metres (s[0] = 0, s[-1] = length)
    heading     [K]     path heading, radians (highway-env convention)
    road_lo/hi  [K]     lateral edges of the drivable road around the path (outer edges of the
                        outermost parallel lanes), metres, right of the path positive (highway-env)
    ok_lo/hi    [K]     lateral band that counts as "in the route lanes" (planned lane +- half a
                        lane + tolerance; wider where a lane change may happen or any lane is fine)
    speed_limit [K]     lane speed limit, m/s

and two int arrays [K], `lanes_left` / `lanes_right`: how many lanes the road has left / right of the
planned lane (what decides whether a lane-change command is feasible there).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

SAMPLE_M = 1.0
RUNOUT_M = 40.0  # the path continues this far past the route end, so planners look beyond it
_ARRAYS = ("xy", "road_lo", "road_hi", "ok_lo", "ok_hi", "speed_limit", "lanes_left", "lanes_right")
GAP_TOLERANCE_M = 0.3  # pieces farther apart than this get a straight connector


@dataclass
class PathPiece:
    """Samples of one part of the route (one lane, a lane change, or a connector)."""

    xy: np.ndarray  # [k, 2]
    road_lo: np.ndarray  # [k]
    road_hi: np.ndarray  # [k]
    ok_lo: np.ndarray  # [k]
    ok_hi: np.ndarray  # [k]
    speed_limit: np.ndarray  # [k]
    lanes_left: np.ndarray | None = None  # [k] int, default 0
    lanes_right: np.ndarray | None = None  # [k] int, default 0

    def __post_init__(self) -> None:
        k = self.xy.shape[0]
        if self.lanes_left is None:
            self.lanes_left = np.zeros(k, dtype=int)
        if self.lanes_right is None:
            self.lanes_right = np.zeros(k, dtype=int)

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def lane_piece(lane, s0: float, s1: float, *, lane_half: float = 2.0, tolerance: float = 1.0,
               road_lo: float | None = None, road_hi: float | None = None) -> PathPiece:
    """Sample a highway-env lane's centre line from s0 to s1 (inclusive).

    `road_lo` / `road_hi` are the lateral offsets of the outermost parallel lane centres (default: this
    lane only); the stored road extent adds half a lane on each side.
    """
    n = max(2, int(np.ceil((s1 - s0) / SAMPLE_M)) + 1)
    ss = np.linspace(s0, s1, n)
    xy = np.array([lane.position(float(s), 0.0) for s in ss], dtype=float)
    half = lane_half + tolerance
    lo = 0.0 if road_lo is None else road_lo
    hi = 0.0 if road_hi is None else road_hi
    return PathPiece(xy=xy, road_lo=np.full(n, lo - lane_half), road_hi=np.full(n, hi + lane_half),
                     ok_lo=np.full(n, -half), ok_hi=np.full(n, half),
                     speed_limit=np.full(n, float(getattr(lane, "speed_limit", 20.0) or 20.0)))


def connector(a: PathPiece, b: PathPiece) -> PathPiece | None:
    """Straight samples strictly between the end of `a` and the start of `b`, if they do not touch."""
    p, q = a.xy[-1], b.xy[0]
    gap = float(np.linalg.norm(q - p))
    if gap <= GAP_TOLERANCE_M:
        return None
    n = int(np.ceil(gap / SAMPLE_M)) + 1
    t = np.linspace(0.0, 1.0, n)[1:-1]
    if t.size == 0:
        return None
    xy = p[None, :] * (1 - t[:, None]) + q[None, :] * t[:, None]

    def blend(name: str) -> np.ndarray:
        u, v = getattr(a, name)[-1], getattr(b, name)[0]
        return u * (1 - t) + v * t

    return PathPiece(xy=xy, road_lo=blend("road_lo"), road_hi=blend("road_hi"), ok_lo=blend("ok_lo"),
                     ok_hi=blend("ok_hi"), speed_limit=np.minimum(a.speed_limit[-1], b.speed_limit[0])
                     * np.ones_like(t), lanes_left=np.full(t.shape, a.lanes_left[-1]),
                     lanes_right=np.full(t.shape, a.lanes_right[-1]))


class RoutePath:
    """The route polyline with projection (world -> s, lateral) and interpolation (s -> pose)."""

    def __init__(self, pieces: list[PathPiece], end_point: np.ndarray | None = None):
        """`end_point`: where the route ends; the path may run on beyond it (planning look-ahead)."""
        if not pieces:
            raise ValueError("a route needs at least one path piece")
        joined: list[PathPiece] = [pieces[0]]
        for piece in pieces[1:]:
            bridge = connector(joined[-1], piece)
            if bridge is not None:
                joined.append(bridge)
            joined.append(piece)
        cat = {name: np.concatenate([getattr(p, name) for p in joined])
               for name in _ARRAYS}
        # Drop duplicated points (a piece starting where the previous one ended).
        step = np.linalg.norm(np.diff(cat["xy"], axis=0), axis=1)
        keep = np.concatenate([[True], step > 1e-6])
        for name in cat:
            cat[name] = cat[name][keep]
        self.xy: np.ndarray = cat["xy"]
        seg = np.diff(self.xy, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self._s_list = self.s.tolist()
        seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        self.heading = np.concatenate([seg_heading, seg_heading[-1:]])
        self.road_lo, self.road_hi = cat["road_lo"], cat["road_hi"]
        self.ok_lo, self.ok_hi = cat["ok_lo"], cat["ok_hi"]
        self.speed_limit = cat["speed_limit"]
        self.lanes_left, self.lanes_right = cat["lanes_left"], cat["lanes_right"]
        self.route_length = self.length
        if end_point is not None:
            n_seg = self.seg_len.shape[0]
            self.route_length = self.project(np.asarray(end_point, float), hint=n_seg - 1,
                                             window=(n_seg, 1))[0]

    @property
    def length(self) -> float:
        """Length of the whole polyline (the route plus its run-out); see `route_length`."""
        return float(self.s[-1])

    def max_gap(self) -> float:
        """Longest distance between consecutive samples (connectors keep it near SAMPLE_M)."""
        return float(self.seg_len.max())

    def curvature(self) -> np.ndarray:
        """Unsigned curvature per sample, 1/m (heading change over arc length, smoothed over 5 m)."""
        dh = np.angle(np.exp(1j * np.diff(self.heading)))
        ds = np.maximum(np.diff(self.s), 1e-6)
        k = np.abs(dh) / ds
        k = np.concatenate([k, k[-1:]])
        width = max(1, int(round(5.0 / SAMPLE_M)))
        kernel = np.ones(width) / width
        return np.convolve(k, kernel, mode="same")

    def project(self, position: np.ndarray, hint: int | None = None, window: tuple[int, int] = (30, 80)
                ) -> tuple[float, float, int]:
        """(s, lateral, segment index) of the closest point; lateral is right-positive (highway-env).

        With a hint (the previous segment index) only a window around it is searched, so a route that
        comes back near itself cannot make the projection jump ahead.
        """
        n_seg = self.seg_len.shape[0]
        if hint is None:
            lo, hi = 0, n_seg
        else:
            lo, hi = max(0, hint - window[0]), min(n_seg, hint + window[1])
        a = self.xy[lo:hi]
        d = self.seg_dir[lo:hi]
        rel = position[None, :] - a
        t = np.clip(np.einsum("ij,ij->i", rel, d), 0.0, self.seg_len[lo:hi])
        foot = a + d * t[:, None]
        dist2 = np.sum((position[None, :] - foot) ** 2, axis=1)
        i = int(np.argmin(dist2))
        k = lo + i
        rel_k = position - foot[i]
        # right normal of direction (dx, dy) in highway-env's frame is (-dy, dx)
        lateral = float(-d[i, 1] * rel_k[0] + d[i, 0] * rel_k[1])
        return float(self.s[k] + t[i]), lateral, k

    def index_at(self, s: float) -> int:
        """Index of the segment containing arc length s (clamped)."""
        i = bisect.bisect_right(self._s_list, float(s)) - 1
        return min(max(i, 0), len(self._s_list) - 2)

    def pose_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """World positions [..., 2] and headings [...] at arc lengths s (clamped to the route)."""
        s_arr = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        k = np.clip(np.searchsorted(self.s, s_arr, side="right") - 1, 0, self.s.shape[0] - 2)
        t = (s_arr - self.s[k])[..., None]
        xy = self.xy[k] + self.seg_dir[k] * t
        return xy, self.heading[k]

    def value_at(self, name: str, s: float) -> float:
        return float(getattr(self, name)[self.index_at(s)])
