"""`tokenbench collect` (killed with SIGKILL mid-run, then resumed) and `tokenbench drive` via the CLI."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tokenbench.cli import main
from tokenbench.sim import dataset

ENV = {**os.environ, "SDL_VIDEODRIVER": "offscreen", "OMP_NUM_THREADS": "1"}


def collect_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "tokenbench", "collect", "--track", "tiny", "--episodes", "4",
            "--out", str(out), "--no-progress", *extra]


def manifest_ids(out: Path) -> list[str]:
    path = out / "manifest.json"
    return [e["id"] for e in json.loads(path.read_text())["episodes"]] if path.exists() else []


def test_collect_killed_mid_run_then_resumed_loses_and_duplicates_nothing(tmp_path):
    out = tmp_path / "data"
    proc = subprocess.Popen(collect_cmd(out), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 90
    while not manifest_ids(out) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = manifest_ids(out)
    assert 1 <= len(first) < 4, "the collection should have been killed after its first episode"
    kept = out / dataset.read_manifest(out).episodes[0]["file"]
    stat = kept.stat()
    done = subprocess.run(collect_cmd(out), env=ENV, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    ids = manifest_ids(out)
    assert len(ids) == len(set(ids)) == 4 and ids[:len(first)] == first
    assert kept.stat().st_mtime_ns == stat.st_mtime_ns and kept.stat().st_ino == stat.st_ino  # not rewritten
    episodes = dataset.load_episodes(out)
    assert [e.meta["route"] for e in episodes] == ["t01", "t02", "t03", "t04"]
    assert sorted(p.name for p in (out / "episodes").iterdir()) == sorted(f"{i}.safetensors" for i in ids)
    # the same directory with another config is refused, naming the manifest
    again = subprocess.run(collect_cmd(out, "--noise", "0.5"), env=ENV, capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and "manifest.json" in again.stderr and "another config" in again.stderr


def test_drive_expert_on_two_routes_writes_and_keeps_results(tmp_path, capsys):
    path = tmp_path / "drive.json"
    args = ["drive", "--agent", "expert", "--track", "tiny", "--routes", "t12,t13", "--json", str(path),
            "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "t12" in out and "t13" in out and "DS 100.0" in out
    record = json.loads(path.read_text())
    assert record["complete"] and len(record["results"]) == 2
    before = path.stat().st_mtime_ns
    assert main(args) == 0  # finished: nothing recomputed, nothing rewritten
    assert path.stat().st_mtime_ns == before
    with pytest.raises(SystemExit) as err:
        main(["drive", "--agent", "brake", "--track", "tiny", "--routes", "t12", "--json", str(path)])
    assert err.value.code == 2 and "another evaluation" in capsys.readouterr().err


def test_drive_runs_report_mean_and_std(capsys):
    assert main(["drive", "--agent", "straight", "--track", "tiny", "--routes", "t16", "--runs", "2",
                 "--no-progress"]) == 0
    assert "mean over 2 runs: DS" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["drive", "--agent", "expert", "--track", "medium"], "unknown track 'medium'"),
    (["drive", "--agent", "expert", "--track", "tiny", "--routes", "t01,zz"], "unknown route id"),
    (["drive", "--track", "tiny"], "give --agent"),
    (["drive", "--agent", "model", "--track", "tiny"], "needs --reducer"),
    (["drive", "--agent", "expert", "--track", "tiny", "--runs", "0"], "--runs must be >= 1"),
    (["collect", "--track", "tiny", "--episodes", "0"], "--episodes must be >= 1"),
    (["collect", "--track", "huge", "--episodes", "1"], "unknown track"),
    (["collect", "--track", "tiny", "--episodes", "1", "--routes", "train"], "invalid choice"),
])
def test_bad_cli_input_exits_2_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2 and message in capsys.readouterr().err
