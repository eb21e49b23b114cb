"""Resume: a run killed with SIGKILL in the middle, rerun with the same arguments, gives the same CSV as an
uninterrupted run, with no duplicate rows and no finished cell recomputed; the killed driver's workers
stop; torn log lines are repaired."""

from __future__ import annotations

import os
import signal
import time

from runhelpers import FAKE, SMOKE, cli, cli_subprocess, driving_view, read_csv

from tokenbench.run.results import JsonlLog

ARGS = [*SMOKE, "--reducers", "all,random,storm,tome", "--budgets", "10,20", "--tracks", "tiny",
        "--runs", "2", "--routes-per-track", "2", "--no-plots"]
N_CELLS = (1 + 3 * 2) * 2


def _wait_for_lines(path, n, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().count("\n") >= n:
            return
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.communicate()}"
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {n} lines in {timeout} s")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigkill_then_rerun_gives_the_uninterrupted_csv(fake, tmp_path):
    reference = tmp_path / "reference"
    assert cli("run", *ARGS, "--workers", "0", "--out", reference) == 0

    out, log, pids = tmp_path / "killed", tmp_path / "evaluated.txt", tmp_path / "pids"
    pids.mkdir()
    # the first 3 cells take 0.3 s; every later one would take 300 s, so the kill lands mid-cell
    env = {"TOKENBENCH_TEST_EVALUATOR": FAKE, "TOKENBENCH_FAKE_SLEEP": "0.3", "TOKENBENCH_FAKE_LOG": str(log),
           "TOKENBENCH_FAKE_HANG_AFTER": "3", "TOKENBENCH_FAKE_PIDS": str(pids)}
    proc = cli_subprocess("run", *ARGS, "--workers", "2", "--out", out, env=env)
    _wait_for_lines(out / "cells.jsonl", 3, proc)
    proc.kill()  # SIGKILL to the driver, as `kill -9 <pid>` would
    proc.wait(timeout=30)
    finished_before = {r["cell_id"] for r in JsonlLog(out / "cells.jsonl").read()}
    assert 3 <= len(finished_before) < N_CELLS

    # its orphaned workers stop within seconds instead of finishing their 300 s cells
    workers = {int(p.name) for p in pids.iterdir()}
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    stuck = [w for w in workers if _alive(w)]
    for w in stuck:
        os.kill(w, signal.SIGKILL)
    assert not stuck, "orphaned workers kept running their cells"

    fake.setenv("TOKENBENCH_FAKE_LOG", str(log))
    assert cli("run", *ARGS, "--workers", "0", "--out", out) == 0  # how cells are executed is not config
    rows = read_csv(out / "results.csv")
    assert len(rows) == N_CELLS == len({r["cell_id"] for r in rows})
    assert driving_view(rows) == driving_view(read_csv(reference / "results.csv"))
    evaluated = log.read_text().split()
    for cid in finished_before:  # a cell logged as finished is never evaluated again
        assert evaluated.count(cid) == 1, cid
    records = JsonlLog(out / "cells.jsonl").read()
    assert len(records) == len({r["cell_id"] for r in records}) == N_CELLS


def test_torn_last_line_is_dropped_and_the_cell_redone(fake, tmp_path):
    out = tmp_path / "run"
    assert cli("run", *ARGS, "--workers", "0", "--out", out) == 0
    expected = driving_view(read_csv(out / "results.csv"))
    cells = out / "cells.jsonl"
    lines = cells.read_text().splitlines(keepends=True)
    cells.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])  # a kill in mid-append
    assert len(JsonlLog(cells).read()) == N_CELLS - 1
    assert cli("run", *ARGS, "--workers", "0", "--out", out) == 0
    assert driving_view(read_csv(out / "results.csv")) == expected
    assert cells.read_text().endswith("\n") and len(JsonlLog(cells).read()) == N_CELLS


def test_corrupt_line_in_the_middle_is_an_error(tmp_path):
    path = tmp_path / "cells.jsonl"
    path.write_text('{"cell_id": "a"}\nnot json\n{"cell_id": "b"}\n')
    try:
        JsonlLog(path).read()
    except ValueError as err:
        assert "cells.jsonl:2" in str(err)
    else:
        raise AssertionError("a corrupt record in the middle of the log must not be skipped silently")
