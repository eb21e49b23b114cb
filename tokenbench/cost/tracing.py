"""Turn a recorded call into something fvcore can trace: tensor inputs traced, everything else held fixed.

TorchScript tracing (which fvcore uses) accepts only tensors (or tuples of them) as inputs and outputs.
A step of a driving MLLM passes dataclasses (buffered frame tokens, a reducer Context) and returns
model-output objects. `BoundCall` wraps one call: its top-level tensor arguments become the traced inputs,
the other arguments enter the trace as constants (fvcore still counts the ops applied to them), and the
output is flattened to a tuple of tensors. `record_calls` captures the arguments every call of some
submodules received during one run, so each part can be counted on its own.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn


def tensor_outputs(out: Any) -> Tensor | tuple[Tensor, ...]:
    """A tensor, or a flat tuple of the tensors inside tuples, lists, mappings and dataclasses."""
    if isinstance(out, Tensor):
        return out
    found: list[Tensor] = []

    def walk(x: Any) -> None:
        if isinstance(x, Tensor):
            found.append(x)
        elif isinstance(x, (tuple, list)):
            for v in x:
                walk(v)
        elif isinstance(x, Mapping):
            for v in x.values():
                walk(v)
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            for f in dataclasses.fields(x):
                walk(getattr(x, f.name))

    walk(out)
    if not found:
        raise TypeError(f"the traced call returned no tensor (got {type(out).__name__})")
    return tuple(found)


def _fresh(value: Any) -> Any:
    # A reducer Context carries output slots the first call filled; give every traced call a clean one.
    fresh = getattr(value, "fresh", None)
    return fresh() if callable(fresh) and not isinstance(value, Tensor) else value


class BoundCall(nn.Module):
    """`call(*args, **kwargs)` as a module whose inputs are the call's top-level tensor arguments.

    `owner` (the module the call runs, or the model the step belongs to) is registered as submodule
    `m`, so fvcore's per-module names are `m.<name>`. `overrides` replace keyword arguments (e.g.
    `use_cache=False`, without which an HF decoder cannot be traced).
    """

    def __init__(self, owner: nn.Module, call: Callable[..., Any], args: tuple[Any, ...],
                 kwargs: dict[str, Any], overrides: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.m = owner
        self.call = call
        self.args = tuple(args)
        self.kwargs = {**kwargs, **(overrides or {})}
        self.arg_slots = [i for i, a in enumerate(self.args) if isinstance(a, Tensor)]
        self.kw_slots = [k for k, v in self.kwargs.items() if isinstance(v, Tensor)]

    def tensors(self) -> tuple[Tensor, ...]:
        """The traced inputs, in the order `forward` takes them."""
        positional = tuple(self.args[i] for i in self.arg_slots)
        return positional + tuple(self.kwargs[k] for k in self.kw_slots)

    def forward(self, *tensors: Tensor) -> Tensor | tuple[Tensor, ...]:
        args = [_fresh(a) for a in self.args]
        kwargs = {k: _fresh(v) for k, v in self.kwargs.items()}
        for i, t in zip(self.arg_slots, tensors):
            args[i] = t
        for k, t in zip(self.kw_slots, tensors[len(self.arg_slots):]):
            kwargs[k] = t
        return tensor_outputs(self.call(*args, **kwargs))


Call = tuple[tuple[Any, ...], dict[str, Any]]


def record_calls(modules: Mapping[str, nn.Module], run: Callable[[], Any]) -> dict[str, list[Call]]:
    """The (args, kwargs) of every call of each named module during `run()` (under no_grad)."""
    calls: dict[str, list[Call]] = {name: [] for name in modules}
    handles = []
    for name, module in modules.items():
        def hook(_m: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any], name: str = name) -> None:
            calls[name].append((tuple(args), dict(kwargs)))

        handles.append(module.register_forward_pre_hook(hook, with_kwargs=True))
    try:
        with torch.no_grad():  # not inference_mode: inference tensors cannot be traced afterwards
            run()
    finally:
        for h in handles:
            h.remove()
    return calls
