"""Peak memory of one call: the tensor high-water mark, the CPU analogue of torch.cuda.max_memory_allocated.

CPU: run the call under torch.profiler with `profile_memory=True` and take the running sum of the
kineto `[memory]` events (one per allocation, negative bytes for a free) in time order; its maximum is
the peak of live tensor bytes allocated during the call, over the state just before it. It is exact on
a known-answer workload and deterministic (tests/cost/test_memory.py), unlike RSS, tracemalloc (blind to
torch) or ru_maxrss (polluted by model loading); see /work/shared/docs/cost-measurement.md §4.
`prof.events()` cannot be used instead: it folds allocations into op rows.
The profiler slows the call down, so memory is measured in its own run, never while timing.

Reported peak = weight bytes (parameters + buffers, resident before the call) + that increment.
CUDA: torch.cuda.max_memory_allocated after resetting the peak stats (it already includes the weights).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from torch import nn


def weight_bytes(module: nn.Module) -> int:
    """Bytes of the module's parameters and buffers (shared tensors counted once)."""
    seen: set[int] = set()
    total = 0
    for tensor in list(module.parameters()) + list(module.buffers()):
        if tensor.data_ptr() in seen and tensor.device.type != "meta":
            continue
        seen.add(tensor.data_ptr())
        total += tensor.numel() * tensor.element_size()
    return total


@contextlib.contextmanager
def _without_kineto_banner() -> Iterator[None]:
    """Drop the "USDT: ... profiler_start/stop" lines kineto's C++ side prints to fd 2 on every profile;
    everything else written to stderr meanwhile is passed on."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # stderr replaced by something without a descriptor
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), fd)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            kept = [ln for ln in capture.read().splitlines(keepends=True) if not ln.startswith(b"USDT:")]
            if kept:
                os.write(fd, b"".join(kept))


def peak_tensor_bytes(fn: Callable[[], object]) -> int:
    """Peak of live CPU tensor bytes allocated by `fn()` over the state just before it (>= 0)."""
    from torch.profiler import ProfilerActivity, profile

    with _without_kineto_banner(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    current = peak = 0
    for event in sorted(events, key=lambda e: e.start_ns()):
        current += event.nbytes()
        peak = max(peak, current)
    return peak


def cuda_peak_bytes(fn: Callable[[], object], device: torch.device) -> int:
    """torch.cuda.max_memory_allocated of `fn()` (absolute: weights and anything resident included)."""
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device)


@dataclass(frozen=True)
class PeakMemory:
    """A measured peak (bytes) and how it was obtained."""

    device: str
    method: str
    weights: int
    peak: int  # weights + activation peak (CPU), or max_memory_allocated (CUDA)

    @property
    def activations(self) -> int:
        return self.peak - self.weights


def measure_peak_memory(fn: Callable[[], object], module: nn.Module) -> PeakMemory:
    """Peak memory of `fn()` (one forward of `module`), on the module's device."""
    params = list(module.parameters())
    device = params[0].device if params else torch.device("cpu")
    weights = weight_bytes(module)
    if device.type == "cuda":
        peak = cuda_peak_bytes(fn, device)
        return PeakMemory(str(device), "torch.cuda.max_memory_allocated", weights, peak)
    if device.type != "cpu":
        raise ValueError(f"peak memory is measured on cpu or cuda, not on {device.type!r}")
    return PeakMemory("cpu", "weights + torch.profiler [memory] tensor peak", weights,
                      weights + peak_tensor_bytes(fn))
