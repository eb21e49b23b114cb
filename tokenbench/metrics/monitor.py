"""The route monitor: RC, IS and DS from per-step facts, and when a route ends (rules.py).

Updated after every policy step with a `StepFacts`:

- RC (route completion, %): s_max, the furthest arc length reached along the route, is monotone;
  progress made while off-road or driving the wrong way is discounted (as in CARLA), and progress in
  one step can never exceed the distance actually driven in it (a projection glitch cannot add
  progress). RC = 100 * (s_max - discounted) / route length, capped at 100.
- IS (infraction score, [0, 1]) = prod over infraction events of their penalty, times
  (1 - fraction of the route length driven on the road but outside the route lanes).
  Off-road, wrong way and outside-route-lanes count once per entry into the state.
- DS = RC * IS per route (so a track's mean DS is not mean RC * mean IS).
- The route is completed when s_max reaches its end (within 1 m) with the ego on the road; then
  RC = 100 % minus any discounted progress.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from .rules import INFRACTIONS, MetricRules


@dataclass(frozen=True)
class StepFacts:
    t: float  # seconds since the route start
    s: float  # arc length of the ego's projection on the route, metres
    lateral: float  # offset from the route path, metres
    speed: float  # m/s
    driven_m: float  # distance driven during this step
    on_road: bool
    wrong_way: bool
    in_route_lanes: bool
    deviation_m: float  # how far outside the road of the route (0 when on it)
    collision: str | None = None  # "vehicle" | "static" on the first crashed step


@dataclass
class RouteResult:
    route_id: str
    track: str
    seed: int  # seed offset of the run (0 = the track's own seeds)
    traffic_seed: int
    ds: float  # %
    rc: float  # %
    is_: float  # [0, 1]
    infractions: dict[str, int]
    outside_route_lanes_m: float
    km_driven: float
    steps: int
    duration_s: float
    termination: str
    route_length_m: float
    agent: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RouteResult:
        return cls(**data)


@dataclass
class RouteMonitor:
    route_length_m: float
    timeout_s: float
    rules: MetricRules = field(default_factory=MetricRules)

    def __post_init__(self) -> None:
        if self.route_length_m <= 0:
            raise ValueError(f"route length must be positive, got {self.route_length_m}")
        self.s_max: float | None = None
        self.discounted_m = 0.0
        self.counts = {name: 0 for name in INFRACTIONS}
        self.outside_m = 0.0
        self.driven_m = 0.0
        self.steps = 0
        self.t = 0.0
        self.stopped_s = 0.0
        self.done = False
        self.termination = ""
        self._was = {"off_road": False, "wrong_way": False, "outside_route_lanes": False}

    def start(self, s0: float) -> None:
        """The ego's arc length at the route start (normally 0)."""
        self.s_max = float(s0)
        self.s_start = float(s0)

    def _enter(self, name: str, now: bool) -> None:
        if now and not self._was[name]:
            self.counts[name] += 1
        self._was[name] = now

    def update(self, f: StepFacts, dt: float) -> None:
        if self.done:
            raise RuntimeError("the route has already ended")
        if self.s_max is None:
            self.start(0.0)
        self.steps += 1
        self.t = f.t
        self.driven_m += f.driven_m
        self._enter("off_road", not f.on_road)
        self._enter("wrong_way", f.on_road and f.wrong_way)
        outside = f.on_road and not f.in_route_lanes
        self._enter("outside_route_lanes", outside)
        if outside:
            self.outside_m += f.driven_m
        gain = f.s - self.s_max
        if gain > 0:
            gain = min(gain, f.driven_m + 0.5)
            if not f.on_road or f.wrong_way:
                self.discounted_m += gain
            self.s_max += gain
        self.stopped_s = self.stopped_s + dt if f.speed < self.rules.blocked_speed else 0.0

        if f.collision is not None:
            self.counts[f"collision_{f.collision}"] += 1
            self._end("collision")
        elif self.s_max >= self.route_length_m - self.rules.complete_tolerance_m and f.on_road:
            self.s_max = max(self.s_max, self.s_start + self.route_length_m)  # completed: RC = 100 %
            self._end("route_completed")
        elif f.deviation_m > self.rules.deviation_m:
            self.counts["route_deviation"] += 1
            self._end("route_deviation")
        elif self.stopped_s >= self.rules.blocked_after_s - 1e-9:
            self.counts["blocked"] += 1
            self._end("blocked")
        elif f.t >= self.timeout_s:
            self.counts["timeout"] += 1
            self._end("timeout")

    def _end(self, reason: str) -> None:
        self.done = True
        self.termination = reason

    def stop(self, reason: str = "stopped") -> None:
        """End the route early from outside (e.g. the episode runner's step limit)."""
        if not self.done:
            self._end(reason)

    @property
    def rc(self) -> float:
        if self.s_max is None:
            return 0.0
        progress = self.s_max - self.s_start - self.discounted_m
        return float(min(100.0, max(0.0, 100.0 * progress / self.route_length_m)))

    @property
    def is_(self) -> float:
        score = 1.0
        for name, penalty in self.rules.penalties.items():
            score *= penalty ** self.counts.get(name, 0)
        score *= max(0.0, 1.0 - self.outside_m / self.route_length_m)
        return float(score)

    @property
    def ds(self) -> float:
        return float(max(0.0, self.rc * self.is_))

    def result(self, *, route_id: str, track: str, seed: int, traffic_seed: int, agent: str = ""
               ) -> RouteResult:
        return RouteResult(route_id=route_id, track=track, seed=seed, traffic_seed=traffic_seed,
                           ds=round(self.ds, 6), rc=round(self.rc, 6), is_=round(self.is_, 6),
                           infractions=dict(self.counts), outside_route_lanes_m=round(self.outside_m, 3),
                           km_driven=round(self.driven_m / 1000.0, 6), steps=self.steps,
                           duration_s=round(self.t, 3), termination=self.termination or "unfinished",
                           route_length_m=round(self.route_length_m, 3), agent=agent)
