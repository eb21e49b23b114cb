"""Split control: drive with one policy's path at the other policy's speed (a closed-loop diagnostic).

Where does a learned driver lose its score: in where it steers, or in how fast it goes there?
`SplitControlPolicy` lets a learner and the privileged expert both answer every step and executes a
mix of the two: the path (the polyline through one policy's waypoints) travelled at the other's
timing (the arc length each of its waypoints lies along its own path). With the learner's path at the
expert's speed, the score lost to braking and speed choice comes back and what remains is steering and
route choice; with the expert's path at the learner's speed, the reverse. It is a diagnostic, not an
agent of the benchmark: it reads privileged state through the expert. The simulator knows nothing of
models: the learner is any non-privileged `Policy`.

    policy = SplitControlPolicy(learner, path_from="learner")   # learner's path, expert's speed
    result = run_route(route, policy)

    retime(path [10,2], timing [10,2]) -> [10,2]   the pure function that mixes two sets of waypoints
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .expert import ExpertPolicy
from .policy import Observation
from .route import Route

SOURCES = ("learner", "expert")


def arc_lengths(waypoints: np.ndarray) -> np.ndarray:
    """[K, 2] waypoints (ego frame, from the origin) -> [K + 1] arc length at the origin and each point."""
    points = np.vstack([np.zeros((1, 2), np.float64), np.asarray(waypoints, np.float64)])
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def retime(path: np.ndarray, timing: np.ndarray) -> np.ndarray:
    """The polyline origin -> path's waypoints, sampled at the arc lengths of timing's waypoints.

    path, timing [K, 2] (ego frame, metres, WAYPOINT_DT apart) -> [K, 2] float32: point k lies on the
    path at the distance timing's point k lies along timing's own polyline, so the result follows
    path's geometry with timing's speed profile. Beyond the path's end the last segment is extended
    straight; a path of zero length (a stopped policy) is extended along the ego's heading (+x).
    """
    path, timing = np.asarray(path, np.float64), np.asarray(timing, np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or timing.shape != path.shape:
        raise ValueError(
            f"retime needs two [K, 2] waypoint arrays of one shape, got {path.shape}, {timing.shape}"
        )
    if not (np.isfinite(path).all() and np.isfinite(timing).all()):
        raise ValueError("retime: waypoints contain NaN or inf")
    points = np.vstack([np.zeros((1, 2)), path])
    s_path, s_want = arc_lengths(path), arc_lengths(timing)[1:]
    seg = np.diff(points, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    moving = np.nonzero(seg_len > 1e-6)[0]
    last_dir = seg[moving[-1]] / seg_len[moving[-1]] if moving.size else np.array([1.0, 0.0])
    out = np.empty_like(path)
    for k, s in enumerate(s_want):
        if s >= s_path[-1]:
            out[k] = points[-1] + (s - s_path[-1]) * last_dir
            continue
        # s lies in segment i: s_path[i] <= s < s_path[i + 1]
        i = int(np.searchsorted(s_path, s, side="right")) - 1
        frac = (s - s_path[i]) / seg_len[i] if seg_len[i] > 1e-6 else 0.0
        out[k] = points[i] + frac * seg[i]
    return out.astype(np.float32)


class SplitControlPolicy:
    """Executes `retime(path, timing)` of the learner's and the expert's waypoints (module docstring)."""

    privileged = True  # the expert needs the World; the learner is handed the observation without it

    def __init__(self, learner, path_from: str = "learner", expert: ExpertPolicy | None = None):
        if getattr(learner, "privileged", False):
            raise ValueError("the learner of SplitControlPolicy must not be privileged")
        if path_from not in SOURCES:
            raise ValueError(f"path_from must be one of {SOURCES}, got {path_from!r}")
        self.learner = learner
        self.expert = expert or ExpertPolicy()
        self.path_from = path_from
        speed_from = "expert" if path_from == "learner" else "learner"
        learner_name = getattr(learner, "name", type(learner).__name__)
        self.name = f"{learner_name}[path={path_from},speed={speed_from}]"

    def reset(self, route: Route, episode_seed: int = 0) -> None:
        self.learner.reset(route, episode_seed=episode_seed)
        self.expert.reset(route, episode_seed=episode_seed)

    def act(self, obs: Observation) -> np.ndarray:
        expert_wp = np.asarray(self.expert.act(obs), dtype=np.float32)
        learner_wp = np.asarray(self.learner.act(replace(obs, privileged=None)), dtype=np.float32)
        if self.path_from == "learner":
            return retime(learner_wp, expert_wp)
        return retime(expert_wp, learner_wp)
