"""`tokenbench run --grow`: a finished run extended by replicates, runs, tracks, reducers or budgets keeps
its cells (never re-evaluated), runs only the new ones, and ends with the results of the larger grid run
from scratch; anything that would change a finished cell's numbers is refused before a file is touched."""

from __future__ import annotations

import json

import pytest
from runhelpers import SMOKE, cli, driving_view, read_csv, tree_snapshot

from tokenbench.run.grid import growth_problems

BASE = [*SMOKE, "--reducers", "all,random", "--budget", "20", "--tracks", "tiny", "--runs", "2",
        "--routes-per-track", "2", "--workers", "0", "--no-plots"]


def _ids(path):
    return path.read_text().split() if path.exists() else []


def test_growing_replicates_runs_only_the_new_cells_and_equals_a_fresh_run(fake, tmp_path):
    grown, fresh, log, prep = tmp_path / "grown", tmp_path / "fresh", tmp_path / "log", tmp_path / "prep"
    assert cli("run", *BASE, "--replicates", "2", "--out", grown) == 0
    first = json.loads((grown / "config.json").read_text())
    fake.setenv("TOKENBENCH_FAKE_LOG", str(log))
    fake.setenv("TOKENBENCH_FAKE_PREPARE_LOG", str(prep))
    assert cli("run", *BASE, "--replicates", "3", "--grow", "--out", grown) == 0
    evaluated = _ids(log)
    assert sorted(evaluated) == sorted(f"{r}/tiny/run{k}/replicate2" for r in ("all@200", "random@20")
                                       for k in (0, 1))
    assert sorted(prep.read_text().split()) == sorted(evaluated)  # weights asked for the new cells only

    assert cli("run", *BASE, "--replicates", "3", "--out", fresh) == 0
    assert driving_view(read_csv(grown / "results.csv")) == driving_view(read_csv(fresh / "results.csv"))
    config = json.loads((grown / "config.json").read_text())
    assert config["config_hash"] == json.loads((fresh / "config.json").read_text())["config_hash"]
    assert [g["config_hash"] for g in config["grown_from"]] == [first["config_hash"]]
    assert config["grown_from"][0]["config"] == first["config"]
    assert "--replicates 3" in (grown / "report.md").read_text()

    # now it is that configuration: a plain rerun resumes it and evaluates nothing
    log.unlink()
    assert cli("run", *BASE, "--replicates", "3", "--out", grown) == 0
    assert _ids(log) == []


def test_growing_along_every_axis_at_once(fake, tmp_path):
    out, fresh, log = tmp_path / "grown", tmp_path / "fresh", tmp_path / "log"
    assert cli("run", *BASE, "--out", out) == 0
    before = {r["cell_id"] for r in read_csv(out / "results.csv")}
    bigger = [*SMOKE, "--reducers", "all,random,storm", "--budgets", "10,20", "--tracks", "tiny,long",
              "--runs", "3", "--routes-per-track", "2", "--workers", "0", "--no-plots", "--replicates", "2"]
    fake.setenv("TOKENBENCH_FAKE_LOG", str(log))
    assert cli("run", *bigger, "--grow", "--out", out) == 0
    assert not before & set(_ids(log))
    fake.delenv("TOKENBENCH_FAKE_LOG")
    assert cli("run", *bigger, "--out", fresh) == 0
    assert driving_view(read_csv(out / "results.csv")) == driving_view(read_csv(fresh / "results.csv"))


def test_grow_on_an_empty_or_same_directory_is_a_plain_run(fake, tmp_path):
    out = tmp_path / "run"
    assert cli("run", *BASE, "--grow", "--out", out) == 0
    config = json.loads((out / "config.json").read_text())
    assert "grown_from" not in config
    assert cli("run", *BASE, "--grow", "--out", out) == 0  # same grid: a resume, config.json as it was
    assert json.loads((out / "config.json").read_text()) == config


@pytest.mark.parametrize(("change", "reason"), [
    (["--runs", "1"], "runs: 2 -> 1"),  # shrinking
    (["--reducers", "random"], "reducers: ['all'] would be dropped"),
    (["--routes-per-track", "1"], "routes_per_track"),  # other routes: other numbers for every cell
    (["--seed", "1"], "seed"),
])
def test_grow_refuses_what_would_change_finished_cells(fake, tmp_path, capsys, change, reason):
    out = tmp_path / "run"
    assert cli("run", *BASE, "--out", out) == 0
    snapshot = tree_snapshot(out)
    args = list(BASE)
    for flag, value in zip(change[::2], change[1::2]):
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
    assert cli("run", *args, "--grow", "--out", out) == 2
    err = capsys.readouterr().err
    assert "--grow cannot extend it" in err and reason in err
    assert tree_snapshot(out) == snapshot


def test_without_grow_a_larger_grid_is_refused_with_the_hint(fake, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli("run", *BASE, "--out", out) == 0
    snapshot = tree_snapshot(out)
    assert cli("run", *BASE, "--replicates", "2", "--out", out) == 2
    assert "add --grow" in capsys.readouterr().err
    assert tree_snapshot(out) == snapshot
    assert cli("run", *BASE, "--seed", "3", "--out", out) == 2  # not a larger grid: no hint
    assert "--grow" not in capsys.readouterr().err


def test_growth_problems_reads_identities_without_the_replicates_key():
    old = {"reducers": ["all"], "budgets": [20], "tracks": ["tiny"], "runs": 2, "seed": 0,
           "keeps_all": {"all": True}}
    assert growth_problems(old, {**old, "replicates": 3}) == []
    assert growth_problems({**old, "replicates": 3}, old) == ["replicates: 3 -> 1 (a grid can only grow)"]
    assert growth_problems(old, {**old, "keeps_all": {"all": False}}) == ["keeps_all: changed for ['all']"]
