"""The output directory of a run: refuse another configuration's results, create, resume.

`check_run_dir` only reads: it runs before anything is created, so a refused directory is left untouched.
`create_run_dir` writes DIR/config.json atomically (once; a resumed run keeps the original file). A run
grown with `--grow` (more reducers, budgets, tracks, runs or training replicates over a finished run of the
same configuration otherwise) rewrites it with the larger grid's identity, keeping every earlier identity
under "grown_from"; the finished cells' records are kept as they are and only the new cells are run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tokenbench.atomic import atomic_write_text

from ..errors import UsageError
from .grid import RunConfig, growth_problems, identity_diff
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


def check_run_dir(root: Path, config: RunConfig, grow: bool = False) -> str:
    """"new" (absent or empty), "resume" (holds this configuration) or, with `grow`, "grow" (holds a
    smaller grid of it, see `grid.growth_problems`). Anything else is a UsageError, raised before a single
    file is touched."""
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
    if old_hash == config.config_hash():
        return "resume"
    old_identity = data.get("config", {})
    diff = identity_diff(old_identity, config.identity())
    problems = growth_problems(old_identity, config.identity())
    if grow and not problems:
        return "grow"
    message = (f"--out {root} holds the results of another configuration (config hash {old_hash}, this run "
               f"is {config.config_hash()}); it differs in: {'; '.join(diff) or 'format'}. ")
    if grow:
        raise UsageError(message + f"--grow cannot extend it: {'; '.join(problems)}. Choose another --out.")
    hint = (" This run's grid contains that run's: add --grow to keep its finished cells and run only the "
            "new ones." if not problems else "")
    raise UsageError(message + "Choose another --out (or rerun with the original arguments to resume)."
                     + hint)


def create_run_dir(root: Path, config: RunConfig, execution: dict[str, Any], grow: bool = False) -> RunDir:
    """Create DIR and its config.json (kept as is on resume; on `grow`, rewritten with this identity and
    the earlier ones under "grown_from"); repair torn log tails."""
    run_dir = RunDir(Path(root))
    run_dir.root.mkdir(parents=True, exist_ok=True)
    now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    data: dict[str, Any] | None = None
    if not run_dir.config_path.exists():
        data = {"format": RUN_FORMAT, "version": RUN_FORMAT_VERSION, "config_hash": config.config_hash(),
                "config": config.identity(), "created": now, "execution": execution}
    elif grow:
        old = read_run_config(run_dir.root)
        if old.get("config_hash") != config.config_hash():
            history = old.pop("grown_from", [])
            earlier = {k: old.get(k) for k in ("config_hash", "config", "created", "execution")}
            data = {**old, "config_hash": config.config_hash(), "config": config.identity(), "created": now,
                    "execution": execution, "grown_from": [*history, earlier]}
    if data is not None:
        atomic_write_text(run_dir.config_path, json.dumps(data, indent=1, sort_keys=True) + "\n")
    run_dir.cells_log.repair()
    run_dir.cost_log.repair()
    return run_dir
