"""`tokenbench run` end to end with the test-double evaluator: grid, files, executors, failures, retries."""

from __future__ import annotations

import json

from runhelpers import SMOKE, cli, driving_view, read_csv

GRID = [*SMOKE, "--reducers", "all,random,storm", "--budgets", "10,20", "--tracks", "tiny,long",
        "--runs", "2", "--routes-per-track", "2"]
# `all` keeps every token, so it is evaluated at T*N only: (1 + 2 reducers x 2 budgets) x 2 tracks x 2 runs
N_CELLS = (1 + 2 * 2) * 2 * 2


def test_grid_end_to_end_serial(fake, tmp_path):
    out = tmp_path / "run"
    assert cli("run", *GRID, "--workers", "0", "--out", out, "--no-plots") == 0
    for name in ("config.json", "cells.jsonl", "cost.jsonl", "results.csv", "results.jsonl", "report.md"):
        assert (out / name).is_file(), name
    rows = read_csv(out / "results.csv")
    assert len(rows) == N_CELLS
    assert len({r["cell_id"] for r in rows}) == N_CELLS
    assert {r["budget"] for r in rows if r["reducer"] == "all"} == {"200"}  # smoke: T*N = 2*100
    assert {r["visual_tokens"] for r in rows if r["reducer"] == "storm"} == {"10", "20"}
    assert all(r["status"] == "ok" and r["cost_status"] == "ok" for r in rows)
    # run r uses traffic seed seed + r
    assert {(r["run"], r["traffic_seed"]) for r in rows} == {("0", "0"), ("1", "1")}
    jsonl = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [j["cell_id"] for j in jsonl] == [r["cell_id"] for r in rows]
    config = json.loads((out / "config.json").read_text())
    assert {r["config_hash"] for r in rows} == {config["config_hash"]}
    assert config["config"]["routes_per_track"] == 2
    assert "Table III" in (out / "report.md").read_text()


def test_process_pool_gives_the_serial_numbers(fake, tmp_path):
    assert cli("run", *GRID, "--workers", "0", "--out", tmp_path / "serial", "--no-plots") == 0
    assert cli("run", *GRID, "--workers", "2", "--out", tmp_path / "pool", "--no-plots") == 0
    serial, pool = read_csv(tmp_path / "serial" / "results.csv"), read_csv(tmp_path / "pool" / "results.csv")
    assert driving_view(serial) == driving_view(pool)


def test_failing_cell_is_recorded_and_retried_on_rerun(fake, tmp_path):
    out = tmp_path / "run"
    bad = "storm@20/long/run1"
    fake.setenv("TOKENBENCH_FAKE_FAIL", bad)
    assert cli("run", *GRID, "--workers", "0", "--out", out, "--no-plots") == 1  # 1: some cell failed
    rows = {r["cell_id"]: r for r in read_csv(out / "results.csv")}
    assert len(rows) == N_CELLS
    assert rows[bad]["status"] == "failed" and "fake failure of" in rows[bad]["error"]
    assert rows[bad]["ds"] == ""
    assert all(r["status"] == "ok" for cid, r in rows.items() if cid != bad)
    fake.delenv("TOKENBENCH_FAKE_FAIL")
    log = tmp_path / "evaluated.txt"
    fake.setenv("TOKENBENCH_FAKE_LOG", str(log))
    assert cli("run", *GRID, "--workers", "0", "--out", out, "--no-plots") == 0
    assert log.read_text().split() == [bad]  # only the failed cell is evaluated again
    rows = read_csv(out / "results.csv")
    assert len(rows) == N_CELLS and all(r["status"] == "ok" for r in rows)


def test_killed_worker_is_retried_and_the_csv_is_complete(fake, tmp_path):
    out = tmp_path / "run"
    victim = "random@10/tiny/run0"
    fake.setenv("TOKENBENCH_FAKE_CRASH_DIR", str(tmp_path))
    fake.setenv("TOKENBENCH_FAKE_CRASH_CELLS", victim)
    assert cli("run", *GRID, "--workers", "2", "--out", out, "--no-plots") == 0
    rows = {r["cell_id"]: r for r in read_csv(out / "results.csv")}
    assert len(rows) == N_CELLS and all(r["status"] == "ok" for r in rows.values())
    assert rows[victim]["attempts"] == "2"


def test_worker_dying_every_attempt_is_recorded_as_failed(fake, tmp_path):
    out = tmp_path / "run"
    victim = "storm@10/tiny/run0"
    fake.setenv("TOKENBENCH_FAKE_CRASH_DIR", str(tmp_path))
    fake.setenv("TOKENBENCH_FAKE_CRASH_CELLS", victim)
    assert cli("run", *GRID, "--workers", "1", "--max-attempts", "1", "--out", out, "--no-plots") == 1
    rows = {r["cell_id"]: r for r in read_csv(out / "results.csv")}
    assert len(rows) == N_CELLS
    assert rows[victim]["status"] == "failed" and "died" in rows[victim]["error"]
    assert sum(r["status"] == "ok" for r in rows.values()) == N_CELLS - 1


def test_failed_training_is_reported_and_drives_nothing(fake, tmp_path, capsys):
    out = tmp_path / "run"
    fake.setenv("TOKENBENCH_FAKE_PREPARE_FAIL", "1")
    assert cli("run", *GRID, "--workers", "0", "--out", out, "--no-plots") == 1
    assert "preparing the weights failed (RuntimeError: fake training failure)" in capsys.readouterr().err
    assert not (out / "cells.jsonl").exists()
    fake.delenv("TOKENBENCH_FAKE_PREPARE_FAIL")
    assert cli("run", *GRID, "--workers", "0", "--out", out, "--no-plots") == 0  # the same command resumes


def test_training_replicates_are_a_grid_axis_paired_by_run(fake, tmp_path):
    """--replicates 2: every cell again for replicate 1 (its own id, the same traffic seeds); replicate 0's
    cells are the cells of a run without replicates; the report gains the replicates table; a directory
    of another replicate count is another configuration."""
    grid = [*SMOKE, "--reducers", "all,random", "--budget", "20", "--tracks", "tiny", "--runs", "2",
            "--routes-per-track", "2", "--workers", "0", "--no-plots"]
    two, one = tmp_path / "two", tmp_path / "one"
    assert cli("run", *grid, "--replicates", "2", "--out", two) == 0
    rows = read_csv(two / "results.csv")
    assert len(rows) == 2 * 2 * 2  # (all + random) x 2 runs x 2 replicates, one track
    assert {(r["replicate"], r["traffic_seed"], r["cell_id"].endswith("/replicate1")) for r in rows} == {
        ("0", "0", False), ("0", "1", False), ("1", "0", True), ("1", "1", True)}
    assert cli("run", *grid, "--out", one) == 0
    plain = read_csv(one / "results.csv")
    assert {r["replicate"] for r in plain} == {"0"}

    def cells(rs):
        return sorted((r["cell_id"], r["ds"], r["rc"], r["is"]) for r in rs)

    assert cells(plain) == cells(r for r in rows if r["replicate"] == "0")
    assert any(a[1] != b[1] for a, b in zip(cells(r for r in rows if r["replicate"] == "1"), cells(plain)))
    report = (two / "report.md").read_text()
    assert "## Training replicates" in report and "--replicates 2" in report
    assert "## Training replicates" not in (one / "report.md").read_text()
    assert cli("run", *grid, "--replicates", "3", "--out", one) == 2  # another identity: refused
