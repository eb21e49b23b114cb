"""Bad arguments and foreign output directories: a clear message, exit code 2, nothing touched."""

from __future__ import annotations

import pytest
from runhelpers import SMOKE, cli, tree_snapshot

BASE = [*SMOKE, "--routes-per-track", "1", "--workers", "0", "--no-plots"]


@pytest.mark.parametrize("args, message", [
    (["--reducers", "stormm"], "unknown reducer 'stormm'; did you mean 'storm'"),
    (["--reducers", "nothing*"], "matches no id"),
    (["--budget", "500"], "budget 500 exceeds the 200 visual tokens of profile 'smoke'"),
    (["--budgets", "20,x"], "--budgets: 'x' is not an integer"),
    (["--budget", "0"], "budget 0 must be a positive number of tokens"),
    (["--tracks", "tiny,medium"], "unknown track 'medium' (choose from tiny, short, long)"),
    (["--runs", "0"], "--runs must be >= 1"),
    (["--replicates", "0"], "--replicates must be >= 1"),
    (["--routes-per-track", "0"], "--routes-per-track must be >= 1"),
    (["--routes-per-track", "99"], "--routes-per-track 99 exceeds the 16 routes"),
    (["--address", "auto"], "--address only applies to --executor ray"),
    (["--protocol", "plug"], "--protocol plug runs training-free reducers only; storm are learned"),
])
def test_bad_argument_exits_2_and_creates_nothing(fake, tmp_path, capsys, args, message):
    out = tmp_path / "run"
    assert cli("run", *BASE, "--reducers", "all,storm", *args, "--out", out) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "tokenbench: error:" in err
    assert not out.exists()


def test_directory_of_another_configuration_is_refused_untouched(fake, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli("run", *BASE, "--reducers", "all,storm", "--budget", "20", "--out", out) == 0
    before = tree_snapshot(out)
    capsys.readouterr()
    assert cli("run", *BASE, "--reducers", "all,storm", "--budget", "10", "--out", out) == 2
    err = capsys.readouterr().err
    assert "holds the results of another configuration" in err
    assert "budgets: [20] -> [10]" in err
    assert tree_snapshot(out) == before
    # the original arguments still resume (nothing to do, nothing recomputed)
    assert cli("run", *BASE, "--reducers", "all,storm", "--budget", "20", "--out", out) == 0


def test_non_run_directory_is_refused_untouched(fake, tmp_path, capsys):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "notes.txt").write_text("not a run\n")
    before = tree_snapshot(out)
    assert cli("run", *BASE, "--reducers", "all", "--out", out) == 2
    assert "holds no config.json" in capsys.readouterr().err
    assert tree_snapshot(out) == before


def test_report_of_a_directory_without_results_exits_2(tmp_path, capsys):
    assert cli("report", tmp_path) == 2
    assert "holds no results.csv" in capsys.readouterr().err
