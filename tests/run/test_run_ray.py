"""`--executor ray` on a local Ray instance (conftest.ray_instance, once per session): same numbers as the
serial run, a killed worker's cell is retried, and without Ray the message says how to install it.
(test_run_real.py runs the real smoke grid under Ray too.)"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from runhelpers import FAKE, REPO, SMOKE, cli, driving_view, read_csv

GRID = [*SMOKE, "--reducers", "all,random,storm", "--budgets", "10,20", "--tracks", "tiny", "--runs", "2",
        "--routes-per-track", "2", "--no-plots"]
N_CELLS = (1 + 2 * 2) * 2


@pytest.mark.ray
def test_ray_grid_equals_the_serial_run(ray_instance, fake, tmp_path):
    assert cli("run", *GRID, "--workers", "0", "--out", tmp_path / "serial") == 0
    assert cli("run", *GRID, "--executor", "ray", "--workers", "2", "--out", tmp_path / "ray") == 0
    serial, on_ray = read_csv(tmp_path / "serial" / "results.csv"), read_csv(tmp_path / "ray" / "results.csv")
    assert len(on_ray) == N_CELLS
    assert driving_view(on_ray) == driving_view(serial)


@pytest.mark.ray
def test_ray_worker_killed_mid_cell_is_retried(ray_instance, fake, tmp_path):
    victim = "storm@20/tiny/run1"
    fake.setenv("TOKENBENCH_FAKE_CRASH_DIR", str(tmp_path))
    fake.setenv("TOKENBENCH_FAKE_CRASH_CELLS", victim)
    out = tmp_path / "ray"
    assert cli("run", *GRID, "--executor", "ray", "--workers", "1", "--out", out) == 0
    rows = {r["cell_id"]: r for r in read_csv(out / "results.csv")}
    assert len(rows) == N_CELLS and all(r["status"] == "ok" for r in rows.values())
    assert rows[victim]["attempts"] == "2"
    assert (tmp_path / (victim.replace("/", "_") + ".crashed")).exists()  # it really died once


@pytest.mark.ray
def test_address_connects_a_separate_driver_to_a_running_cluster(ray_instance, tmp_path):
    """`--address` as on a cluster: another process, the `tokenbench run` driver, joins this Ray instance."""
    address = ray_instance.get_runtime_context().gcs_address
    out = tmp_path / "cluster"
    proc = subprocess.run([sys.executable, "-m", "tokenbench", "run", *GRID, "--executor", "ray", "--address",
                           address, "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "TOKENBENCH_TEST_EVALUATOR": FAKE})
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = read_csv(out / "results.csv")
    assert len(rows) == N_CELLS and all(r["status"] == "ok" for r in rows)


def test_without_ray_the_message_says_how_to_install_it(tmp_path):
    out = tmp_path / "run"
    code = ("import sys; sys.modules['ray'] = None\n"  # makes `import ray` fail, as if not installed
            "from tokenbench.cli import main\n"
            f"sys.exit(main({['run', *GRID, '--executor', 'ray', '--out', str(out)]!r}))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "TOKENBENCH_TEST_EVALUATOR": FAKE})
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'tokenbench[ray]'" in proc.stderr
    assert not out.exists()
