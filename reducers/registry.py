"""The reducer registry: `register`, `create`, `available`, `resolve`.

Built-in reducers register themselves when `reducers` is imported (one module per method);
third-party packages add theirs through the entry-point group `tokenbench.reducers`, whose entry
points name a module (importing it registers) or a `Reducer` subclass (registered under the
entry point's name).
"""

from __future__ import annotations

import difflib
import fnmatch
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, TypeVar

from .api import Reducer

ENTRY_POINT_GROUP = "tokenbench.reducers"

_REGISTRY: dict[str, type[Reducer]] = {}
_entry_points_loaded = False

R = TypeVar("R", bound=type[Reducer])


def register(reducer_id: str) -> Callable[[R], R]:
    """Class decorator: `@register("tome") class ToMe(Reducer): ...`."""
    if not reducer_id or reducer_id != reducer_id.strip() or "," in reducer_id or "*" in reducer_id:
        raise ValueError(f"invalid reducer id {reducer_id!r} (no spaces, commas or wildcards)")

    def deco(cls: R) -> R:
        if not (isinstance(cls, type) and issubclass(cls, Reducer)):
            raise TypeError(f"@register({reducer_id!r}) needs a Reducer subclass, got {cls!r}")
        existing = _REGISTRY.get(reducer_id)
        if existing is not None and existing is not cls:
            raise ValueError(f"reducer id {reducer_id!r} is already registered by {existing.__module__}")
        cls.id = reducer_id
        _REGISTRY[reducer_id] = cls
        return cls

    return deco


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        obj = ep.load()  # importing a module registers its reducers
        if isinstance(obj, type) and issubclass(obj, Reducer) and ep.name not in _REGISTRY:
            register(ep.name)(obj)


def available() -> list[str]:
    """Sorted ids of every registered reducer."""
    _load_entry_points()
    return sorted(_REGISTRY)


def get_class(reducer_id: str) -> type[Reducer]:
    """The class registered under `reducer_id`; unknown ids get a ValueError with suggestions."""
    _load_entry_points()
    try:
        return _REGISTRY[reducer_id]
    except KeyError:
        raise ValueError(_unknown_message(reducer_id)) from None


def create(name: str, budget: int = 120, **hparams: Any) -> Reducer:
    """Build the reducer `name` with the given budget and hyper-parameters (an nn.Module)."""
    return get_class(name)(budget=budget, **hparams)


def resolve(spec: str) -> list[str]:
    """Turn a spec into ids: "all" (or "*") alone = every id; otherwise a comma list of ids and
    wildcards ("storm*"), in the order given, without duplicates. Inside a list, "all" is the
    identity reducer's id."""
    ids = available()
    spec = spec.strip()
    if spec in ("all", "*"):
        return ids
    out: list[str] = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            raise ValueError(f"empty item in reducer spec {spec!r}")
        if any(ch in item for ch in "*?["):
            matched = [i for i in ids if fnmatch.fnmatchcase(i, item)]
            if not matched:
                raise ValueError(f"reducer pattern {item!r} matches no id; available: {', '.join(ids)}")
        elif item in _REGISTRY:
            matched = [item]
        else:
            raise ValueError(_unknown_message(item))
        out.extend(m for m in matched if m not in out)
    return out


def spec_for(ids: list[str]) -> str:
    """The spec that `resolve` turns back into `ids` (as a set, in `resolve`'s order for "all"):
    "all" for every id, else the comma list, where the identity reducer alone is "all,all" (alone,
    "all" would mean every reducer)."""
    if not ids:
        raise ValueError("no reducer ids to write a spec for")
    if set(ids) == set(available()):
        return "all"
    return "all,all" if list(ids) == ["all"] else ",".join(ids)


def _unknown_message(name: str) -> str:
    ids = sorted(_REGISTRY)
    close = difflib.get_close_matches(name, ids, n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    return f"unknown reducer {name!r}{hint} (available: {', '.join(ids)})"
