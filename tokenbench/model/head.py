"""Waypoint head: the two-layer MLP of LMDrive / SToRM §III-D, T+ = 10 future waypoints.

    hidden [B, H] (the LLM's last hidden state at the read-out position) -> waypoints [B, T+, 2]

Waypoints are ego-frame metres (x forward, y left), WAYPOINT_DT = 0.25 s apart (tokenbench.sim.spec).
The output layer is scaled by `scale` metres so that a unit-variance output covers the typical waypoint
range at initialisation (an optimisation convenience; it changes nothing the MLP could not learn).
"""

from __future__ import annotations

from torch import Tensor, nn

from tokenbench.sim.spec import WAYPOINTS


class WaypointHead(nn.Module):
    def __init__(self, hidden: int, waypoints: int = WAYPOINTS, scale: float = 10.0) -> None:
        super().__init__()
        self.waypoints, self.scale = waypoints, scale
        self.net = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 2 * waypoints))

    def forward(self, hidden: Tensor) -> Tensor:
        return (self.net(hidden) * self.scale).view(hidden.shape[0], self.waypoints, 2)
