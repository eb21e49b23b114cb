"""Aggregates over routes and over repeated runs, CARLA-leaderboard style.

- per run (a list of RouteResult): DS, RC and IS are each the arithmetic mean over routes (so mean
  DS != mean RC x mean IS); infractions per km = total count / total km actually driven (odometer,
  floor 0.001 km, as the leaderboard's floor);
- over runs (R runs of the same routes with different seed offsets): mean and sample std (ddof=1)
  of each run's means.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from .monitor import RouteResult
from .rules import INFRACTIONS

MIN_KM = 0.001


def results_frame(results: Sequence[RouteResult]) -> pd.DataFrame:
    """One row per route result, infraction counts as columns."""
    rows = []
    for r in results:
        row = {k: v for k, v in r.to_dict().items() if k != "infractions"}
        row.update({name: r.infractions.get(name, 0) for name in INFRACTIONS})
        rows.append(row)
    return pd.DataFrame(rows)


def summarize(results: Sequence[RouteResult]) -> dict[str, Any]:
    if not results:
        raise ValueError("no route results to summarise")
    df = results_frame(results)
    km = max(float(df["km_driven"].sum()), MIN_KM)
    return {
        "routes": int(len(df)),
        "ds": float(df["ds"].mean()),
        "rc": float(df["rc"].mean()),
        "is": float(df["is_"].mean()),
        "km_driven": float(df["km_driven"].sum()),
        "steps": int(df["steps"].sum()),
        "infractions_per_km": {name: float(df[name].sum()) / km for name in INFRACTIONS},
        "terminations": {k: int(v) for k, v in df["termination"].value_counts().sort_index().items()},
    }


def mean_std(values: Sequence[float]) -> dict[str, float]:
    """Mean and sample std (ddof=1; 0.0 for a single value) of per-run values: the "± std" of every table."""
    if not len(values):
        raise ValueError("no values to summarise")
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}


def summarize_runs(runs: Sequence[Sequence[RouteResult]]) -> dict[str, Any]:
    """Mean +- std over runs of the per-run means (std is 0.0 for a single run)."""
    if not runs:
        raise ValueError("no runs to summarise")
    per_run = [summarize(r) for r in runs]
    out: dict[str, Any] = {"runs": len(per_run), "per_run": per_run}
    for key in ("ds", "rc", "is"):
        out[key] = mean_std([s[key] for s in per_run])
    return out
