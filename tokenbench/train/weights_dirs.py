"""Where the weights and the data live: the package's shipped weights, $TOKENBENCH_HOME and its copies.

    tokenbench/assets/weights/<profile>/   shipped (safetensors); never written
    $TOKENBENCH_HOME/<profile>/             what a user trains (default ~/.cache/tokenbench), beside a copy
                                            of the shipped files when those lack something a run needs
    $TOKENBENCH_HOME/data/<profile>/        the collected episodes and the feature / pseudo-label caches
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from tokenbench.atomic import atomic_path
from tokenbench.model.build import resolve_profile
from tokenbench.profiles import Profile

from .checkpoints import encoder_path

PACKAGED_WEIGHTS = Path(__file__).resolve().parents[1] / "assets" / "weights"


def home() -> Path:
    return Path(os.environ.get("TOKENBENCH_HOME") or Path.home() / ".cache" / "tokenbench")


def default_weights_dir(profile: str | Profile) -> Path:
    """Packaged weights (tokenbench/assets/weights/<profile>/) if shipped, else $TOKENBENCH_HOME/<profile>."""
    prof = resolve_profile(profile)
    packaged = PACKAGED_WEIGHTS / prof.name
    if encoder_path(packaged).exists():
        return packaged
    return home() / prof.name


def is_packaged(root: Path | str) -> bool:
    """True for the package's own weights folder (tokenbench/assets/weights/...), which is never written."""
    return Path(root).resolve().is_relative_to(PACKAGED_WEIGHTS.resolve())


def user_weights_dir(profile: str | Profile, packaged: Path) -> Path:
    """$TOKENBENCH_HOME/<profile>, holding a copy of every shipped file.

    Training something the shipped weights do not cover (another budget, `--llm PATH`) happens here: the
    package folder may be read-only, and it must keep only what was shipped. With the copy this folder
    holds everything a run needs, so one weights directory serves the whole run. Files trained here are
    never touched (their config hashes decide whether they are used). A copy of a shipped checkpoint
    (its header carries `stored_dtype`, which only `tokenbench.train.ship` writes) that no longer equals
    the package's file is replaced, with its report: after an update that ships new weights, the old
    copies would otherwise be refused for their stale hashes.
    """
    dest = home() / resolve_profile(profile).name
    for src in sorted(Path(packaged).rglob("*")):
        out = dest / src.relative_to(packaged)
        if not src.is_file() or (src.suffix == ".json" and src.with_suffix(".safetensors").is_file()):
            continue  # a checkpoint's report travels with its checkpoint
        if out.exists() and not (src.suffix == ".safetensors" and is_stale_copy(out, src)):
            continue
        with atomic_path(out) as tmp:
            shutil.copyfile(src, tmp)
        report = src.with_suffix(".json")
        if src.suffix == ".safetensors" and report.is_file():
            with atomic_path(out.with_suffix(".json")) as tmp:
                shutil.copyfile(report, tmp)
    return dest


def is_stale_copy(copy: Path, shipped: Path) -> bool:
    """True if `copy` came from a package (it has `stored_dtype` in its header) and differs from `shipped`."""
    import filecmp

    from safetensors import safe_open

    with safe_open(str(copy), framework="pt") as fh:
        shipped_copy = "stored_dtype" in (fh.metadata() or {})
    return shipped_copy and not filecmp.cmp(copy, shipped, shallow=False)


def default_data_dir(profile: str | Profile) -> Path:
    return home() / "data" / resolve_profile(profile).name

