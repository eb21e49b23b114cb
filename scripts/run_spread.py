"""Where a cell's run-to-run spread comes from: per-route spread over runs, from a run's cells.jsonl.

Issue 5 asks for a std over three runs <= 3 DS. A run's DS is the mean over the track's R routes, and
run r drives every route with traffic seed r, so the runs differ only in traffic. If the routes varied
independently, the std of the mean would be sqrt(sum_r var_r) / R, with var_r the variance of route r's
DS over the runs; this prints that prediction beside the measured std, the mean per-route std, how many
routes end differently (termination) in some run, and the routes a cell would need for the predicted
std to reach `--target` at the same per-route spread (R * (predicted / target)^2).

    python scripts/run_spread.py reports/default-tracks [--target 3]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pandas as pd

from tokenbench.run.routes import route_table


def spread(routes: pd.DataFrame, target: float = 3.0) -> pd.DataFrame:
    """Per (reducer, budget, track, training replicate): measured std of the run means and the
    per-route decomposition (a replicate is another model: its runs are never pooled with another's)."""
    out = []
    keys = ["reducer", "budget", "track", "replicate"]
    for (reducer, budget, track, replicate), g in routes.groupby(keys, sort=True):
        runs = g["run"].nunique()
        if runs < 2:
            continue
        wide = g.pivot_table(index="route", columns="run", values="ds")
        wide = wide.dropna()  # routes driven in every run
        n_routes = len(wide)
        run_means = wide.mean(axis=0)
        per_route_var = wide.var(axis=1, ddof=1)
        predicted = math.sqrt(float(per_route_var.sum())) / n_routes
        ends = g.groupby("route")["termination"].nunique()
        out.append(
            {
                "reducer": reducer,
                "budget": budget,
                "track": track,
                "replicate": replicate,
                "runs": runs,
                "routes": n_routes,
                "std_measured": float(run_means.std(ddof=1)),
                "std_predicted": predicted,
                "route_std_mean": float(per_route_var.pow(0.5).mean()),
                "routes_ending_differently": int((ends > 1).sum()),
                "routes_for_target": math.ceil(n_routes * (predicted / target) ** 2),
            }
        )
    return pd.DataFrame(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", type=Path, help="a `tokenbench run` output folder (its cells.jsonl)")
    ap.add_argument("--target", type=float, default=3.0, help="std target, DS points (default 3)")
    args = ap.parse_args()
    table = spread(route_table(args.report / "cells.jsonl"), args.target)
    pd.set_option("display.width", 200)
    print(table.round(2).to_string(index=False))


if __name__ == "__main__":
    main()
