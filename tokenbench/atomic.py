"""Atomic file writes: readers see the old file or the new one, never half of one.

Every result, episode and checkpoint of tokenbench is written this way, so a run killed at any moment
(even by SIGKILL) leaves no truncated file behind to be mistaken for a finished one.

    with atomic_path(path) as tmp:   # a temp file in path's folder; renamed over path on success
        save_file(tensors, tmp)
    atomic_write_text(path, text) / atomic_write_bytes(path, data) / atomic_write_json(path, payload)
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: Path | str, mode: int = 0o644) -> Iterator[str]:
    """Yield a temp path next to `path`; after the block, fsync it and os.replace it over `path`.

    On an exception the temp file is removed and `path` is untouched. `mode`: mkstemp creates 0600;
    results and data are meant for everyone to read.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb") as fh:  # flush whatever the block wrote to disk before the rename
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: Path | str, text: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)


def atomic_write_json(path: Path | str, payload: Any, indent: int | None = 1) -> None:
    atomic_write_text(path, json.dumps(payload, indent=indent, default=str) + "\n")
