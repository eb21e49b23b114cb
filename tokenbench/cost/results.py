"""The JSON results file of `tokenbench cost`: written atomically after every row, resumed on rerun.

    {"kind": ..., "version": 1, "settings": {...}, "rows": [{...}, ...], ...}

A rerun with the same path and settings reuses the rows already there and computes only the missing
ones; a file written with other settings is never overwritten (the caller gets a ValueError naming the
settings that differ).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tokenbench.atomic import atomic_write_json

VERSION = 1


class ResultsFile:
    """Rows keyed by `key_fields`, persisted to `path` (or kept in memory when path is None)."""

    def __init__(self, path: Path | None, kind: str, settings: dict[str, Any], key_fields: tuple[str, ...]):
        self.path = path
        self.kind = kind
        self.settings = json.loads(json.dumps(settings, default=str))  # as it reads back from disk
        self.key_fields = key_fields
        self.rows: list[dict[str, Any]] = []
        self.extra: dict[str, Any] = {}
        self.resumed = 0
        if path is not None and path.exists():
            self._load(path)

    def _load(self, path: Path) -> None:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: exists but is not a readable results file ({err}); "
                             "move it away or choose another --json path") from None
        if data.get("kind") != self.kind or data.get("version") != VERSION:
            raise ValueError(f"{path}: holds {data.get('kind')!r} v{data.get('version')} results, not "
                             f"{self.kind!r} v{VERSION}; choose another --json path")
        old = data.get("settings", {})
        differ = sorted(k for k in set(old) | set(self.settings) if old.get(k) != self.settings.get(k))
        if differ:
            detail = ", ".join(f"{k}: {old.get(k)!r} there vs {self.settings.get(k)!r} now" for k in differ)
            raise ValueError(f"{path}: was written with other settings ({detail}); it is not overwritten — "
                             "choose another --json path")
        self.rows = list(data.get("rows", []))
        self.resumed = len(self.rows)

    def key(self, row: dict[str, Any]) -> tuple[Any, ...]:
        return tuple(row.get(k) for k in self.key_fields)

    def get(self, **key: Any) -> dict[str, Any] | None:
        wanted = tuple(key[k] for k in self.key_fields)
        return next((r for r in self.rows if self.key(r) == wanted), None)

    def add(self, row: dict[str, Any]) -> None:
        if self.get(**{k: row.get(k) for k in self.key_fields}) is not None:
            raise ValueError(f"row {self.key(row)} is already in the results")
        self.rows.append(row)
        self.save()

    def save(self) -> None:
        if self.path is not None:
            payload = {"kind": self.kind, "version": VERSION, "settings": self.settings, "rows": self.rows}
            payload.update(self.extra)
            atomic_write_json(self.path, payload)
