"""Per-route results of a run's cells as one table (what the diagnostic scripts read).

A `tokenbench run` cell is one (reducer, budget, track, run); its record in cells.jsonl holds the
track's route results. `route_table(cells_jsonl)` flattens the latest record of every finished cell
into one row per route:

    reducer, budget, track, run, route, ds, termination
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from tokenbench.run.results import JsonlLog, latest_by_key


def route_table(cells_jsonl: Path) -> pd.DataFrame:
    """One row per (reducer, budget, track, run, replicate, route) of the cells whose latest record is
    ok (replicate: the training replicate, 0 where a run has none)."""
    rows = []
    for cell in latest_by_key(JsonlLog(cells_jsonl).read(), "cell_id").values():
        if cell.get("status") != "ok":
            continue
        for r in cell["route_results"]:
            rows.append(
                {
                    "reducer": cell["reducer"],
                    "budget": int(cell["budget"]),
                    "track": r["track"],
                    "run": int(cell["run"]),
                    "replicate": int(cell.get("replicate", 0)),
                    "route": r["route_id"],
                    "ds": float(r["ds"]),
                    "termination": r["termination"],
                }
            )
    if not rows:
        raise ValueError(f"{cells_jsonl}: no finished cell with route results")
    return pd.DataFrame(rows)
