"""End-to-end cost of one step of a driving MLLM: MACs per part, peak memory, FPS.

One step = a new frame through encoder -> reducer -> projector -> LLM (one prefill of S = visual + text
positions) -> head. The model is anything that follows this protocol (`tokenbench.model.build_mllm`'s
DrivingMLLM does; `tokenbench.cost.reference.ReferenceStep` does, for tests and benchmarks):

    model                      an nn.Module in eval mode, with the submodules
      .encoder                 frame(s) -> visual tokens [B, N, D]
      .reducer                 a `reducers.Reducer` (its `macs(T, N, D)`, `output_count(T, N)`, and the
                               geometry attributes `frames`, `tokens_per_frame`, `dim`)
      .projector               [B, K, D] -> [B, K, h]
      .llm                     a transformers causal LM (`.config`; `.model` is its decoder)
      .head                    LLM hidden state(s) -> waypoints
    model.example_inputs(batch=1) -> a dict (keyword) or tuple (positional) of inputs for one step
    model.stream_step(**inputs)  (or, for a model without `stream_step`, model(**inputs) / model(*inputs))
                               runs ONE end-to-end step. The LLM decoder (`llm.model`) must be called
                               exactly once (a prefill, no decode loop); counting forces `use_cache=False`
                               (TorchScript cannot trace a DynamicCache). Tensor inputs are traced; other
                               inputs (e.g. a dataclass of buffered frame tokens) are held fixed. For a
                               stochastic reducer whose inputs bring no `generator`, a seeded one is
                               passed when the step method takes a `generator` argument.

Counting (fvcore convention, MACs at the given batch). First choice: the whole step is traced once and
split by submodule, so work outside the five parts (glue) is seen as `other`. If TorchScript cannot trace
the step (some reducers use ops it rejects, e.g. `scatter_` with a bool value), each part is counted on
the arguments it received during a recorded run instead; `other` is then unknown (0, flagged by
`count_method`) and a reducer that cannot be traced has no traced count. Either way the LLM part
excludes the lm head, the reducer part is the reducer's declared `macs()` (its traced count is kept for
reference), and the LLM part is checked against the analytic formula at the S the decoder received.
"""

from __future__ import annotations

import inspect
import platform
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .analytic import DecoderShape, kv_cache_bytes, prefill_macs, transient_bytes
from .flops import count_macs, hf_decoder
from .memory import PeakMemory, measure_peak_memory, weight_bytes
from .timing import TimingStats, time_call
from .tracing import BoundCall, record_calls

PARTS = ("encoder", "reducer", "projector", "llm", "head")


def check_protocol(model: nn.Module) -> None:
    """Raise TypeError naming what the model lacks for the protocol of this module."""
    missing = [p for p in PARTS if not isinstance(getattr(model, p, None), nn.Module)]
    if missing:
        raise TypeError(f"{type(model).__name__} lacks the submodule(s) {', '.join(missing)} "
                        f"(the cost protocol needs .{', .'.join(PARTS)})")
    if not callable(getattr(model, "example_inputs", None)):
        raise TypeError(f"{type(model).__name__} has no example_inputs(batch) method")
    for attr in ("macs", "output_count", "frames", "tokens_per_frame", "dim"):
        if not hasattr(model.reducer, attr):
            raise TypeError(f"{type(model).__name__}.reducer has no {attr!r} (it must be a reducers.Reducer)")
    if not hasattr(model.llm, "config"):
        raise TypeError(f"{type(model).__name__}.llm has no .config (it must be a transformers causal LM)")


@dataclass
class StepInputs:
    """The example inputs of one step, bound to the step method; calling it runs one step."""

    model: nn.Module
    args: tuple[Any, ...]
    kwargs: dict[str, Any]

    @classmethod
    def of(cls, model: nn.Module, batch: int = 1) -> StepInputs:
        if not isinstance(batch, int) or isinstance(batch, bool) or batch < 1:
            raise ValueError(f"batch must be a positive int, got {batch!r}")
        inputs = model.example_inputs(batch=batch)
        if isinstance(inputs, dict):
            step = cls(model, (), dict(inputs))
        elif isinstance(inputs, tuple):
            step = cls(model, inputs, {})
        else:
            raise TypeError(f"example_inputs must return a tuple or a dict, got {type(inputs).__name__}")
        step._seed_stochastic_reducer()
        return step

    def _seed_stochastic_reducer(self) -> None:
        """A stochastic reducer needs ctx.generator: when the inputs bring none and the step method takes
        a `generator` argument, pass a seeded one (the same rule for every stochastic reducer)."""
        if not getattr(self.model.reducer, "stochastic", False) or "generator" in self.kwargs:
            return
        try:
            params = inspect.signature(self.method).parameters
        except (TypeError, ValueError):
            return
        if "generator" in params:
            self.kwargs["generator"] = torch.Generator().manual_seed(0)

    @property
    def method(self) -> Callable[..., Any]:
        """`model.stream_step` when the model has one (DrivingMLLM), else the model itself."""
        return getattr(self.model, "stream_step", self.model)

    def run(self) -> Any:
        return self.method(*self.args, **self.kwargs)

    def __call__(self) -> Any:
        with torch.inference_mode():
            return self.run()


@dataclass(frozen=True)
class LLMCall:
    batch: int
    seq_len: int
    use_cache: bool


def _llm_call(args: tuple[Any, ...], kwargs: dict[str, Any], config: Any) -> LLMCall:
    x = kwargs.get("inputs_embeds")
    if x is None:
        x = kwargs.get("input_ids", args[0] if args else None)
    if not isinstance(x, Tensor):
        raise TypeError("the LLM decoder was called without input_ids or inputs_embeds")
    use_cache = kwargs.get("use_cache")
    use_cache = bool(getattr(config, "use_cache", False)) if use_cache is None else bool(use_cache)
    return LLMCall(int(x.shape[0]), int(x.shape[1]), use_cache)


@dataclass
class StepCount:
    """MACs of one end-to-end step (batch `batch`), by part; fvcore convention."""

    batch: int
    visual_tokens: int
    text_tokens: int  # every non-visual LLM position (instruction and any special tokens)
    seq_len: int
    llm_keeps_cache: bool  # whether the decoder call built a KV cache (for the memory estimate)
    encoder: int
    reducer: int  # the reducer's declared macs() x batch
    reducer_traced: int | None  # what fvcore saw inside the reducer (reference only; None: untraceable)
    projector: int
    llm: int  # fvcore, decoder without lm head
    llm_analytic: int
    lm_head: int  # excluded from the total by convention
    head: int
    other: int  # traced work outside the five parts (0 when counted part by part)
    count_method: str = "whole step"
    uncounted_ops: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.encoder + self.reducer + self.projector + self.llm + self.head + self.other

    @property
    def llm_disagreement(self) -> float:
        return abs(self.llm - self.llm_analytic) / max(self.llm_analytic, 1)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out.update(total=self.total, llm_disagreement=self.llm_disagreement)
        return out


@dataclass
class _PartCounts:
    encoder: int
    reducer_traced: int | None
    projector: int
    decoder: int
    lm_head: int
    head: int
    other: int
    method: str
    uncounted: list[str]


def _count_whole_step(step: StepInputs) -> _PartCounts:
    model = step.model
    traced = BoundCall(model, step.method, step.args, step.kwargs)
    config = model.llm.config
    saved = getattr(config, "use_cache", None)
    config.use_cache = False  # the step usually leaves use_cache to the config
    try:
        with torch.no_grad():
            counted = count_macs(traced, traced.tensors())
    finally:
        config.use_cache = saved
    part = {p: counted.module(f"m.{p}") for p in PARTS}
    lm_head = counted.module("m.llm.lm_head")
    return _PartCounts(
        encoder=part["encoder"], reducer_traced=part["reducer"], projector=part["projector"],
        decoder=part["llm"] - lm_head, lm_head=lm_head, head=part["head"],
        other=counted.total - sum(part.values()), method="whole step",
        uncounted=counted.uncounted_matmul_ops,
    )


def _count_part_by_part(step: StepInputs, reason: str) -> _PartCounts:
    model = step.model
    modules = {p: getattr(model, p) for p in ("encoder", "reducer", "projector", "head")}
    modules["decoder"] = hf_decoder(model.llm)
    lm_head = model.llm.get_output_embeddings() if hasattr(model.llm, "get_output_embeddings") else None
    if isinstance(lm_head, nn.Module):
        modules["lm_head"] = lm_head
    calls = record_calls(modules, step.run)
    uncounted: set[str] = set()

    def count(name: str) -> int:
        total = 0
        for args, kwargs in calls.get(name, []):
            overrides = {"use_cache": False} if name == "decoder" else None
            bound = BoundCall(modules[name], modules[name], args, kwargs, overrides)
            with torch.no_grad():
                counted = count_macs(bound, bound.tensors())
            uncounted.update(counted.uncounted_matmul_ops)
            total += counted.total
        return total

    try:
        reducer_traced: int | None = count("reducer")
    except RuntimeError:  # the reducer itself is what TorchScript rejects; its declared macs() stand
        reducer_traced = None
    return _PartCounts(
        encoder=count("encoder"), reducer_traced=reducer_traced, projector=count("projector"),
        decoder=count("decoder"), lm_head=count("lm_head"), head=count("head"), other=0,
        method=f"part by part (the whole step is not traceable: {reason.splitlines()[0][:160]})",
        uncounted=sorted(uncounted),
    )


def count_step(model: nn.Module, batch: int = 1) -> StepCount:
    """Count one end-to-end step of `model` (see the module docstring for the protocol)."""
    check_protocol(model)
    step = StepInputs.of(model, batch)
    decoder = hf_decoder(model.llm)
    recorded = record_calls({"decoder": decoder}, step.run)["decoder"]
    if len(recorded) != 1:
        raise ValueError(f"the step called the LLM decoder {len(recorded)} times; cost counts one prefill "
                         "per step (no decode loop)")
    call = _llm_call(*recorded[0], model.llm.config)
    reducer = model.reducer
    geometry = (reducer.frames, reducer.tokens_per_frame, reducer.dim)
    visual = reducer.output_count(geometry[0], geometry[1])
    try:
        parts = _count_whole_step(step)
    except RuntimeError as err:  # TorchScript rejected an op of the step
        parts = _count_part_by_part(step, str(err))
    return StepCount(
        batch=batch, visual_tokens=visual, text_tokens=call.seq_len - visual, seq_len=call.seq_len,
        llm_keeps_cache=call.use_cache, encoder=parts.encoder, reducer=reducer.macs(*geometry) * batch,
        reducer_traced=parts.reducer_traced, projector=parts.projector, llm=parts.decoder,
        llm_analytic=prefill_macs(DecoderShape.from_hf_config(model.llm.config), call.seq_len,
                                  batch=call.batch),
        lm_head=parts.lm_head, head=parts.head, other=parts.other, count_method=parts.method,
        uncounted_ops=parts.uncounted,
    )


@dataclass(frozen=True)
class MemoryEstimate:
    """Analytic peak of one step: weights + KV cache + the largest LLM transient (bytes)."""

    weights: int
    kv_cache: int
    transient: int

    @property
    def total(self) -> int:
        return self.weights + self.kv_cache + self.transient


def estimate_step_memory(model: nn.Module, count: StepCount) -> MemoryEstimate:
    """Weights (all parts) + KV cache (if the decoder keeps one) + max(logits, MLP, attention) of the LLM.

    The encoder's and reducer's own transients are not modelled.
    """
    config = model.llm.config
    shape = DecoderShape.from_hf_config(config)
    value_bytes = next(model.llm.parameters()).element_size()
    logit_positions = count.lm_head // max(count.batch * shape.hidden * shape.vocab, 1)
    kv = kv_cache_bytes(shape, count.seq_len, value_bytes, count.batch) if count.llm_keeps_cache else 0
    transient = transient_bytes(
        shape, count.seq_len, value_bytes, logit_positions=logit_positions, logits_bytes=value_bytes,
        eager_attention=getattr(config, "_attn_implementation", "sdpa") == "eager", batch=count.batch,
    ).largest
    return MemoryEstimate(weight_bytes(model), kv, transient)


def provenance(model: nn.Module, batch: int = 1) -> dict[str, Any]:
    """What every measured number must be reported with."""
    import transformers

    param = next(model.parameters())
    return {
        "device": str(param.device),
        "dtype": str(param.dtype).replace("torch.", ""),
        "threads": torch.get_num_threads(),
        "attention": getattr(model.llm.config, "_attn_implementation", "unknown"),
        "batch": batch,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "cpu": cpu_name(),
    }


def cpu_name(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name and its widest vector extension, e.g. "AMD EPYC (avx2)": timings (and, by
    floating point, closed loops) differ between the CPUs a machine of one kind can be drawn with.
    Falls back to platform.processor() / machine() where /proc/cpuinfo is missing."""
    try:
        info = Path(cpuinfo).read_text()
    except OSError:
        return platform.processor() or platform.machine()
    model = next((line.split(":", 1)[1].strip() for line in info.splitlines()
                  if line.startswith("model name")), "") or platform.machine()
    flags = set(next((line.split(":", 1)[1].split() for line in info.splitlines()
                      if line.startswith("flags")), []))
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")
    return f"{model} ({simd})" if simd else model


@dataclass
class StepCost:
    count: StepCount
    memory: PeakMemory | None
    memory_estimate: MemoryEstimate
    timing: TimingStats | None
    provenance: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        memory = None
        if self.memory is not None:
            memory = {**asdict(self.memory), "activations": self.memory.activations}
        return {
            "count": self.count.to_dict(),
            "memory": memory,
            "memory_estimate": {**asdict(self.memory_estimate), "total": self.memory_estimate.total},
            "timing": None if self.timing is None else self.timing.to_dict(),
            "provenance": self.provenance,
        }


def step_callable(model: nn.Module, batch: int = 1) -> Callable[[], Any]:
    """One end-to-end step on fixed example inputs, under inference_mode (for timing)."""
    check_protocol(model)
    return StepInputs.of(model, batch)


def step_cost(model: nn.Module, *, batch: int = 1, measure_memory: bool = True, measure_fps: bool = True,
              warmup: int = 3, iters: int = 10) -> StepCost:
    """Count, measure the peak memory of, and time one end-to-end step (memory, timing: separate runs)."""
    count = count_step(model, batch)
    step = StepInputs.of(model, batch)
    step()  # warm-up before the memory run, so one-time allocations (oneDNN, caches) are not counted
    memory = measure_peak_memory(step, model) if measure_memory else None
    timing = time_call(step, warmup=warmup, iters=iters) if measure_fps else None
    prov = provenance(model, batch)
    prov.update(warmup=warmup, iters=iters, timed=measure_fps)
    return StepCost(count, memory, estimate_step_memory(model, count), timing, prov)
