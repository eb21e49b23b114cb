"""Helpers for the `tokenbench run` tests: the test-double evaluator, in-process and subprocess CLI calls.

(A plain module, not conftest.py: tests import from it by name.)
"""

from __future__ import annotations

import csv
import hashlib
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FAKE = f"{HERE / 'fake_evaluator.py'}:FakeEvaluator"
FAKE_KNOBS = ("TOKENBENCH_FAKE_SLEEP", "TOKENBENCH_FAKE_LOG", "TOKENBENCH_FAKE_CRASH_DIR",
              "TOKENBENCH_FAKE_CRASH_CELLS", "TOKENBENCH_FAKE_FAIL",
              "TOKENBENCH_FAKE_PREPARE_FAIL", "TOKENBENCH_FAKE_PREPARE_LOG", "TOKENBENCH_FAKE_PIDS",
              "TOKENBENCH_FAKE_HANG_AFTER")
SMOKE = ["--profile", "smoke", "--no-progress"]


def cli(*args: str) -> int:
    """`tokenbench ARGS` in this process; returns the exit code (usage errors exit via SystemExit(2))."""
    from tokenbench.cli import main

    try:
        return main([str(a) for a in args])
    except SystemExit as exc:
        return int(exc.code or 0)


def cli_subprocess(*args: str, env: dict[str, str] | None = None, **kwargs) -> subprocess.Popen:
    full_env = {**os.environ, "SDL_VIDEODRIVER": "offscreen", **(env or {})}
    return subprocess.Popen([sys.executable, "-m", "tokenbench", *map(str, args)], cwd=REPO, env=full_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def driving_view(rows: list[dict[str, str]]) -> list[tuple]:
    """The rows without the columns that legitimately differ between runs (cost, timing, host, commit)."""
    from tokenbench.run.results import NONDETERMINISTIC_COLUMNS

    return [tuple((k, v) for k, v in row.items() if k not in NONDETERMINISTIC_COLUMNS) for row in rows]


def tree_snapshot(root: Path) -> dict[str, tuple[int, int, str]]:
    """path -> (size, mtime_ns, sha256) for everything under root (to prove a directory was untouched)."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            st = p.stat()
            digest = hashlib.sha256(p.read_bytes()).hexdigest()
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns, digest)
    return out
