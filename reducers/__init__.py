"""tokenbench reducers: interchangeable visual-token reducers behind one API.

    import reducers
    r = reducers.create("storm", budget=120)          # an nn.Module
    ctx = reducers.Context(T=30, N=100, ...)          # geometry + optional signals
    out = r.reduce(tokens, ctx)                       # [B, 3000, 256] -> [B, 120, 256]

`reducers.available()` lists the ids, `reducers.resolve("storm*")` expands a spec, and
`@reducers.register("my-id")` adds a method (one file per method, see README "Adding a reducer").
This package imports nothing from `tokenbench`.
"""

from __future__ import annotations

import importlib

from .api import SIGNALS, Context, Reducer, frame_budgets
from .registry import available, create, get_class, register, resolve, spec_for

# One module per method; importing registers it. A missing one is an ImportError, never a silently
# shorter `available()`.
_BUILTIN_MODULES = (
    "all_tokens",
    "random_select",
    "tome",
    "prumerge",
    "divprune",
    "visionzip",
    "hired",
    "qformer",
    "hicom",
    "storm",
)

for _name in _BUILTIN_MODULES:
    importlib.import_module(f"{__name__}.{_name}")

__all__ = [
    "SIGNALS",
    "Context",
    "Reducer",
    "available",
    "create",
    "frame_budgets",
    "get_class",
    "register",
    "resolve",
    "spec_for",
]
