"""scripts/split_control_table.py: the split-control records and the model's cells as one table."""

import json
from pathlib import Path

import pytest

from tokenbench.run.routes import route_table


@pytest.fixture(scope="module")
def module(load_script):
    return load_script("split_control_table")


def record(path: Path, results: dict[str, tuple[float, str]], complete: bool = True) -> None:
    path.write_text(json.dumps({"complete": complete, "results": [
        {"track": "tiny", "route_id": r, "ds": ds, "termination": end, "seed": 0}
        for r, (ds, end) in results.items()]}))


def test_rows_per_scenario_and_track(module, tmp_path, capsys):
    split = tmp_path / "split"
    split.mkdir()
    # t01 is an intersection route, t07 a roundabout (tokenbench/sim/routes/tiny.toml)
    record(split / "learner-tiny.json", {"t01": (20.0, "collision"), "t07": (40.0, "route_deviation")})
    record(split / "expert-tiny.json", {"t01": (80.0, "route_completed"), "t07": (100.0, "route_completed")})
    routes = [{"route_id": "t01", "track": "tiny", "ds": 30.0, "termination": "collision"},
              {"route_id": "t07", "track": "tiny", "ds": 70.0, "termination": "route_completed"}]
    cell = {"cell_id": "all@600/tiny/run0", "reducer": "all", "budget": 600, "run": 0, "status": "ok",
            "route_results": routes}
    other = {**cell, "cell_id": "random@120/tiny/run0", "reducer": "random", "budget": 120}
    (tmp_path / "cells.jsonl").write_text(json.dumps(cell) + "\n" + json.dumps(other) + "\n")
    assert module.main([str(split), "--model", str(tmp_path)]) == 0
    assert "expert path, model speed" in capsys.readouterr().out
    model = route_table(tmp_path / "cells.jsonl")
    frame = module.table(module.split_rows(split), model[model["reducer"] == "all"])
    assert len(frame) == 3 * 3  # (all, intersection, roundabout) x three agents
    row = {(r.scenario, r.agent): (r.episodes, r.ds, r.ends) for r in frame.itertuples()}
    assert row[("intersection", "model")] == (1, 30.0, "coll 1")
    assert row[("intersection", "expert path, model speed")] == (1, 80.0, "done 1")
    assert row[("roundabout", "model path, expert speed")] == (1, 40.0, "dev 1")
    assert row[("all", "model")][:2] == (2, 50.0)  # the random cell is not the model's
    assert sorted(row[("all", "model")][2].split()) == sorted("coll 1 done 1".split())


def test_an_unfinished_record_is_refused(module, tmp_path):
    record(tmp_path / "learner-tiny.json", {"t01": (20.0, "collision")}, complete=False)
    with pytest.raises(ValueError, match="not complete"):
        module.split_rows(tmp_path)
    with pytest.raises(ValueError, match="no learner"):
        module.split_rows(tmp_path / "nothing-here")
