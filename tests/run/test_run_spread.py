"""scripts/run_spread.py: the per-route decomposition of a cell's run-to-run spread."""

import json
import math
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def run_spread(load_script):
    return load_script("run_spread")


def write_cells(
    path: Path, ds: dict[str, list[float]], reducer: str = "random", error_run: int | None = None
):
    """cells.jsonl with one cell per run; ds[route][run] is that route's DS."""
    runs = len(next(iter(ds.values())))
    with path.open("w") as fh:
        for run in range(runs):
            routes = [
                {
                    "route_id": r,
                    "track": "tiny",
                    "ds": v[run],
                    "termination": "collision" if v[run] < 50 else "route_completed",
                }
                for r, v in ds.items()
            ]
            cell = {
                "cell_id": f"{reducer}@120/tiny/run{run}",
                "reducer": reducer,
                "budget": 120,
                "run": run,
                "status": "failed" if run == error_run else "ok",
                "route_results": routes,
            }
            fh.write(json.dumps(cell) + "\n")


def test_spread_matches_the_formula(run_spread, tmp_path):
    ds = {"t01": [100.0, 40.0, 100.0], "t02": [60.0, 60.0, 60.0], "t03": [20.0, 80.0, 50.0]}
    write_cells(tmp_path / "cells.jsonl", ds)
    row = run_spread.spread(run_spread.route_table(tmp_path / "cells.jsonl")).iloc[0]
    means = [sum(v[r] for v in ds.values()) / 3 for r in range(3)]
    mu = sum(means) / 3
    assert row["std_measured"] == pytest.approx(math.sqrt(sum((m - mu) ** 2 for m in means) / 2))
    var = [sum((x - sum(v) / 3) ** 2 for x in v) / 2 for v in ds.values()]
    assert row["std_predicted"] == pytest.approx(math.sqrt(sum(var)) / 3)
    assert row["route_std_mean"] == pytest.approx(sum(math.sqrt(x) for x in var) / 3)
    assert row["routes_ending_differently"] == 2  # t01 and t03 change termination, t02 does not
    assert row["routes_for_target"] == math.ceil(3 * (row["std_predicted"] / 3.0) ** 2)
    assert (row["runs"], row["routes"]) == (3, 3)


def test_failed_cells_are_left_out_and_an_empty_log_is_an_error(run_spread, tmp_path):
    write_cells(tmp_path / "cells.jsonl", {"t01": [10.0, 20.0, 30.0]}, error_run=2)
    assert run_spread.spread(run_spread.route_table(tmp_path / "cells.jsonl")).iloc[0]["runs"] == 2
    # the failed cell retried: its latest record counts, once
    lines = (tmp_path / "cells.jsonl").read_text().splitlines()
    retried = json.loads(lines[2]) | {"status": "ok"}
    with (tmp_path / "cells.jsonl").open("a") as fh:
        fh.write(json.dumps(retried) + "\n")
    routes = run_spread.route_table(tmp_path / "cells.jsonl")
    assert len(routes) == 3 and run_spread.spread(routes).iloc[0]["runs"] == 3
    (tmp_path / "empty.jsonl").write_text("")
    with pytest.raises(ValueError, match="no finished cell"):
        run_spread.route_table(tmp_path / "empty.jsonl")


def test_training_replicates_are_never_pooled(run_spread, tmp_path):
    write_cells(tmp_path / "cells.jsonl", {"t01": [10.0, 20.0, 30.0]})
    lines = (tmp_path / "cells.jsonl").read_text().splitlines()
    with (tmp_path / "cells.jsonl").open("a") as fh:
        for line in lines:  # replicate 1: the same cells, 50 DS higher
            c = json.loads(line)
            c["cell_id"] += "/replicate1"
            c["replicate"] = 1
            for r in c["route_results"]:
                r["ds"] += 50.0
            fh.write(json.dumps(c) + "\n")
    table = run_spread.spread(run_spread.route_table(tmp_path / "cells.jsonl"))
    assert list(table["replicate"]) == [0, 1] and list(table["runs"]) == [3, 3]
    assert table["std_measured"].tolist() == pytest.approx([10.0, 10.0])
