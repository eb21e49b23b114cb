"""Driving metrics: per-step infraction monitor, per-route RC / IS / DS, aggregation over routes and runs.

Nothing here knows about highway-env: the simulator turns its state into `StepFacts` each policy step
(`tokenbench.sim.probe`), and `RouteMonitor` turns the sequence into a `RouteResult`.
"""

from .aggregate import mean_std, summarize, summarize_runs
from .monitor import RouteMonitor, RouteResult, StepFacts
from .rules import PENALTIES, MetricRules

__all__ = ["PENALTIES", "MetricRules", "RouteMonitor", "RouteResult", "StepFacts", "mean_std", "summarize",
           "summarize_runs"]
