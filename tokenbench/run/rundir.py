"""The output directory of a run: refuse another configuration's results, create, resume.

`check_run_dir` only reads: it runs before anything is created, so a refused directory is left untouched.
`create_run_dir` writes DIR/config.json atomically (once; a resumed run keeps the original file).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tokenbench.atomic import atomic_write_text

from ..errors import UsageError
from .grid import RunConfig, identity_diff
from .results import RUN_FORMAT, RUN_FORMAT_VERSION, JsonlLog


@dataclass(frozen=True)
class RunDir:
    root: Path

    @property
    def config_path(self) -> Path:
        return self.root / "config.json"

    @property
    def cells_log(self) -> JsonlLog:
        return JsonlLog(self.root / "cells.jsonl")

    @property
    def cost_log(self) -> JsonlLog:
        return JsonlLog(self.root / "cost.jsonl")

    @property
    def results_csv(self) -> Path:
        return self.root / "results.csv"

    @property
    def report_path(self) -> Path:
        return self.root / "report.md"

    @property
    def plots_dir(self) -> Path:
        return self.root / "plots"


def read_run_config(root: Path) -> dict[str, Any]:
    path = Path(root) / "config.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UsageError(f"{path}: not a readable run configuration ({err})") from None
    if data.get("format") != RUN_FORMAT:
        raise UsageError(f"{path}: not a {RUN_FORMAT} configuration file")
    return data


def check_run_dir(root: Path, config: RunConfig) -> str:
    """"new" (absent or empty) or "resume" (holds this configuration). Anything else is a UsageError,
    raised before a single file is touched."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise UsageError(f"--out {root} exists and is not a directory")
    if not root.exists() or not any(root.iterdir()):
        return "new"
    if not (root / "config.json").exists():
        raise UsageError(
            f"--out {root} is not empty and holds no config.json, so it is not a tokenbench run directory; "
            "choose another --out"
        )
    data = read_run_config(root)
    old_hash = data.get("config_hash")
    if old_hash != config.config_hash():
        diff = identity_diff(data.get("config", {}), config.identity())
        raise UsageError(
            f"--out {root} holds the results of another configuration (config hash {old_hash}, this run is "
            f"{config.config_hash()}); it differs in: {'; '.join(diff) or 'format'}. "
            "Choose another --out (or rerun with the original arguments to resume)."
        )
    return "resume"


def create_run_dir(root: Path, config: RunConfig, execution: dict[str, Any]) -> RunDir:
    """Create DIR and its config.json (kept as is on resume); repair torn log tails."""
    run_dir = RunDir(Path(root))
    run_dir.root.mkdir(parents=True, exist_ok=True)
    if not run_dir.config_path.exists():
        data = {
            "format": RUN_FORMAT, "version": RUN_FORMAT_VERSION, "config_hash": config.config_hash(),
            "config": config.identity(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "execution": execution,
        }
        atomic_write_text(run_dir.config_path, json.dumps(data, indent=1, sort_keys=True) + "\n")
    run_dir.cells_log.repair()
    run_dir.cost_log.repair()
    return run_dir
