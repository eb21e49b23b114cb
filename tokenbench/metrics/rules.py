"""Infraction penalties and termination rules of the proxy metric (and how they differ from LangAuto).

LangAuto uses the CARLA Leaderboard-1.0 scoring (landscape §B.1): IS multiplies 0.50 per pedestrian
collision, 0.60 per vehicle collision, 0.65 per static collision, 0.70 per red light, 0.80 per stop
sign, and (1 - fraction of the route driven outside the route lanes); route deviation, timeout and
"agent blocked" end the route without a penalty. The proxy keeps the vehicle/static collision values
and the outside-lanes factor, has no pedestrians, lights or signs, and adds three documented penalties
(simulator-notes §4): off-road 0.80 and wrong-way 0.70 per entry into the state (CARLA only discounts
their progress, which the proxy does too), and blocked 0.70 (as the Leaderboard-2.0 scenario timeout).

Termination: route completed; collision (highway-env stops a crashed vehicle, so unlike CARLA a
collision ends the route); blocked (speed < 0.5 m/s for 15 s; CARLA: < 0.1 m/s for 180 s on much
longer routes); route deviation (more than 6 m outside the road of the route, ~8 m from the nearest
route lane centre; CARLA: 30 m); timeout (3 x the route's free-flow driving time + 10 s, computed by
the simulator from the route's speed profile; CARLA: 0.8 s per metre + 5 s, ~5x a typical CARLA
driving time, which here would let a crawling agent run for minutes on one route).
"""

from __future__ import annotations

from dataclasses import dataclass, field

PENALTIES: dict[str, float] = {
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "off_road": 0.80,
    "wrong_way": 0.70,
    "blocked": 0.70,
}

INFRACTIONS = ("collision_vehicle", "collision_static", "off_road", "wrong_way", "outside_route_lanes",
               "blocked", "route_deviation", "timeout")

TERMINATIONS = ("route_completed", "collision", "blocked", "route_deviation", "timeout", "stopped")


@dataclass(frozen=True)
class MetricRules:
    penalties: dict[str, float] = field(default_factory=lambda: dict(PENALTIES))
    blocked_speed: float = 0.5  # m/s
    blocked_after_s: float = 15.0
    deviation_m: float = 6.0  # beyond the road edges of the route
    complete_tolerance_m: float = 1.0  # the route counts as completed this close to its end
    timeout_factor: float = 3.0  # x free-flow driving time
    timeout_slack_s: float = 10.0

    def timeout_s(self, free_flow_s: float) -> float:
        return self.timeout_factor * float(free_flow_s) + self.timeout_slack_s
