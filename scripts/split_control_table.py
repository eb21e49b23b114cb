"""The split-control diagnostic as one table: DS and episode ends per track and scenario kind.

Reads the records `scripts/split_control.py --json DIR/{learner,expert}-<track>.json` wrote and the
model's own cells from a `tokenbench run` output (its cells.jsonl, reducer `--reducer`), and prints,
per track and scenario kind of the route files (intersection, roundabout, freeway), the mean DS and
how the episodes ended for: the model alone, the model's path at the expert's speed ("learner" records)
and the expert's path at the model's speed ("expert" records).

    python scripts/split_control_table.py reports/split-control --model reports/default-tracks
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import pandas as pd

from tokenbench.run.routes import route_table
from tokenbench.sim.tracks import load_track

AGENTS = {"model": "model", "learner": "model path, expert speed", "expert": "expert path, model speed"}
ENDS = {"route_completed": "done", "collision": "coll", "route_deviation": "dev"}


def split_rows(directory: Path) -> pd.DataFrame:
    """One row per route result of the split-control records in `directory`: agent, track, route, ds,
    termination."""
    rows = []
    for path in sorted(directory.glob("*.json")):
        side = path.stem.split("-")[0]
        if side not in ("learner", "expert"):
            continue
        record = json.loads(path.read_text())
        if not record.get("complete"):
            raise ValueError(f"{path}: the record is not complete; finish it with scripts/split_control.py")
        for r in record["results"]:
            rows.append({"agent": side, "track": r["track"], "route": r["route_id"], "ds": float(r["ds"]),
                         "termination": r["termination"]})
    if not rows:
        raise ValueError(f"{directory}: no learner-*.json / expert-*.json records")
    return pd.DataFrame(rows)


def table(split: pd.DataFrame, model: pd.DataFrame) -> pd.DataFrame:
    """Per (track, scenario, agent): episodes, mean DS, episode ends."""
    both = pd.concat([model.assign(agent="model")[split.columns], split], ignore_index=True)
    both = both[both["track"].isin(set(split["track"]))]
    kinds = {(t, r.id): r.scenario for t in both["track"].unique() for r in load_track(t)}
    both["scenario"] = [kinds[(t, r)] for t, r in zip(both["track"], both["route"], strict=True)]
    out = []
    for scope in ("scenario", "all"):
        keys = ["track", "scenario", "agent"] if scope == "scenario" else ["track", "agent"]
        for key, g in both.groupby(keys, sort=False):
            track, scenario, agent = key if scope == "scenario" else (key[0], "all", key[1])
            ends = Counter(g["termination"])
            out.append({"track": track, "scenario": scenario, "agent": AGENTS[agent], "episodes": len(g),
                        "ds": round(float(g["ds"].mean()), 1),
                        "ends": " ".join(f"{ENDS.get(k, k)} {v}" for k, v in ends.most_common())})
    order = {t: i for i, t in enumerate(("tiny", "short", "long"))}
    frame = pd.DataFrame(out)
    frame["_t"] = frame["track"].map(order)
    frame["_a"] = frame["agent"].map({v: i for i, v in enumerate(AGENTS.values())})
    return frame.sort_values(["_t", "scenario", "_a"]).drop(columns=["_t", "_a"]).reset_index(drop=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("split_dir", type=Path, help="folder of the split_control.py --json records")
    ap.add_argument("--model", type=Path, required=True,
                    help="a tokenbench run output (or its cells.jsonl) with the model's cells")
    ap.add_argument("--reducer", default="all")
    args = ap.parse_args(argv)
    cells = args.model / "cells.jsonl" if args.model.is_dir() else args.model
    model = route_table(cells)
    # the split-control records drove the recipe's own model: a run's training replicates are others
    model = model[(model["reducer"] == args.reducer) & (model["replicate"] == 0)]
    if model.empty:
        raise SystemExit(f"{cells}: no finished cells of reducer {args.reducer!r}")
    print(table(split_rows(args.split_dir), model).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
