"""End-to-end step cost on the reference composition (real parts): per-part MACs, reducer macs(), protocol."""

from __future__ import annotations

import platform
from dataclasses import dataclass
from typing import ClassVar

import pytest
import torch
from torch import Tensor

import reducers
from tokenbench.cost.pipeline import count_step, cpu_name, step_cost
from tokenbench.cost.reference import ReferenceStep
from tokenbench.profiles import get_profile
from tokenbench.sim.spec import SENSORS, WAYPOINTS

SMOKE = get_profile("smoke")


class FirstTokens(reducers.Reducer):
    """Test reducer (not registered): keeps the first `budget` tokens and declares a known MAC count."""

    declared: ClassVar[int] = 12_345

    def _reduce(self, tokens: Tensor, ctx: reducers.Context) -> Tensor:
        return tokens[:, : self.budget]

    def macs(self, T: int, N: int, D: int) -> int:
        return self.declared


def expected_parts(profile, visual: int, batch: int = 1) -> dict[str, int]:
    d, h = profile.dim, profile.llm.hidden
    side = SENSORS.rgb_shape[0] // 4  # first conv: kernel 4, stride 4
    conv1 = side * side * (d // 2) * 3 * 4 * 4
    conv2 = profile.grid[0] * profile.grid[1] * d * (d // 2) * 3 * 3
    return {"encoder": batch * (conv1 + conv2), "projector": batch * visual * d * h,
            "head": batch * (h * h + h * WAYPOINTS * 2)}


def test_all_token_step_known_parts() -> None:
    count = count_step(ReferenceStep(SMOKE, "all"))
    visual = SMOKE.frames * SMOKE.tokens_per_frame
    assert (count.visual_tokens, count.text_tokens, count.seq_len) == (visual, SMOKE.text_tokens,
                                                                       visual + SMOKE.text_tokens)
    parts = expected_parts(SMOKE, visual)
    assert (count.encoder, count.projector, count.head) == (parts["encoder"], parts["projector"],
                                                            parts["head"])
    assert count.llm == count.llm_analytic > 0
    assert count.lm_head == 0 and count.reducer == 0 and count.other == 0
    assert count.total == count.encoder + count.projector + count.llm + count.head


@pytest.mark.parametrize("batch", [1, 2])
def test_reducer_macs_are_added(batch: int) -> None:
    model = ReferenceStep(SMOKE, "all")
    model.reducer = FirstTokens(budget=20, dim=SMOKE.dim, frames=SMOKE.frames,
                                tokens_per_frame=SMOKE.tokens_per_frame)
    count = count_step(model, batch=batch)
    assert count.reducer == batch * FirstTokens.declared
    assert count.visual_tokens == 20 and count.seq_len == 20 + SMOKE.text_tokens
    parts = expected_parts(SMOKE, 20, batch)
    assert count.projector == parts["projector"] and count.encoder == parts["encoder"]
    assert count.llm == count.llm_analytic
    declared = batch * FirstTokens.declared
    assert count.total == count.encoder + declared + count.projector + count.llm + count.head


class ScatterMask(FirstTokens):
    """Same output, but built with an op TorchScript cannot trace (scatter_ with a bool value)."""

    def _reduce(self, tokens: Tensor, ctx: reducers.Context) -> Tensor:
        keep = torch.zeros(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        keep.scatter_(1, torch.arange(self.budget).expand(tokens.shape[0], -1), True)
        return tokens[keep].view(tokens.shape[0], self.budget, tokens.shape[2])


def test_untraceable_step_is_counted_part_by_part() -> None:
    geometry = dict(dim=SMOKE.dim, frames=SMOKE.frames, tokens_per_frame=SMOKE.tokens_per_frame)
    traceable, untraceable = ReferenceStep(SMOKE, "all"), ReferenceStep(SMOKE, "all")
    traceable.reducer, untraceable.reducer = FirstTokens(20, **geometry), ScatterMask(20, **geometry)
    whole, parts = count_step(traceable), count_step(untraceable)
    assert whole.count_method == "whole step" and parts.count_method.startswith("part by part")
    assert parts.reducer_traced is None and parts.reducer == FirstTokens.declared
    for name in ("encoder", "projector", "llm", "llm_analytic", "head", "seq_len", "total"):
        assert getattr(parts, name) == getattr(whole, name), name


def test_the_driving_mllm_follows_the_protocol() -> None:
    model_pkg = pytest.importorskip("tokenbench.model")
    model = model_pkg.build_mllm(SMOKE, reducer="divprune", budget=20).eval()
    count = count_step(model)
    assert count.visual_tokens == 20 and count.llm == count.llm_analytic > 0
    assert count.reducer == model.reducer.macs(SMOKE.frames, SMOKE.tokens_per_frame, SMOKE.dim)
    assert count.encoder > 0 and count.projector > 0 and count.head > 0 and count.lm_head == 0


def test_a_registered_reducer_reports_its_own_macs() -> None:
    model = ReferenceStep(SMOKE, "divprune", budget=20)
    count = count_step(model)
    assert count.reducer == model.reducer.macs(SMOKE.frames, SMOKE.tokens_per_frame, SMOKE.dim)
    assert count.visual_tokens == 20


def test_step_cost_measures_memory_and_times_with_provenance() -> None:
    cost = step_cost(ReferenceStep(SMOKE, "random", budget=20), iters=10, warmup=1)
    assert len(cost.timing.samples) == 10
    assert cost.memory.peak > cost.memory.weights == cost.memory_estimate.weights
    assert cost.memory_estimate.kv_cache > 0  # the reference step lets the decoder keep its cache
    prov = cost.provenance
    assert prov["threads"] == torch.get_num_threads() and prov["attention"] == "sdpa"
    assert (prov["device"], prov["dtype"], prov["iters"]) == ("cpu", "float32", 10)


def test_cpu_name_gives_the_model_and_its_widest_vector_extension(tmp_path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx avx2 fma\n")
    assert cpu_name(info) == "AMD EPYC (avx2)"
    info.write_text("model name\t: Intel Xeon\nflags\t: avx2 avx512f avx512bw\n")
    assert cpu_name(info) == "Intel Xeon (avx512f)"
    assert cpu_name(tmp_path / "missing") == (platform.processor() or platform.machine())


@dataclass
class Buffered:
    """A non-tensor input (like DrivingMLLM's FrameTokens history)."""

    tokens: Tensor


class KeywordStep(ReferenceStep):
    """The DrivingMLLM shape of the protocol: keyword inputs, a non-tensor input, `stream_step`."""

    def example_inputs(self, batch: int = 1) -> dict:
        rgb, ids = super().example_inputs(batch)
        return {"rgb": rgb, "history": Buffered(self.history.expand(batch, -1, -1)), "instruction_ids": ids}

    def stream_step(self, rgb: Tensor, history: Buffered, instruction_ids: Tensor) -> Tensor:
        return self.forward(rgb, instruction_ids)


def test_keyword_inputs_and_stream_step() -> None:
    base = count_step(ReferenceStep(SMOKE, "all"))
    keyword = count_step(KeywordStep(SMOKE, "all"))
    assert keyword.to_dict() == base.to_dict()


class TwoPrefills(ReferenceStep):
    def forward(self, rgb: Tensor, instruction_ids: Tensor) -> Tensor:
        super().forward(rgb, instruction_ids)
        return super().forward(rgb, instruction_ids)


def test_protocol_violations_are_named() -> None:
    with pytest.raises(TypeError, match="encoder"):
        count_step(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="2 times"):
        count_step(TwoPrefills(SMOKE, "all"))
    with pytest.raises(ValueError, match="budget must be in"):
        ReferenceStep(SMOKE, "random", budget=SMOKE.frames * SMOKE.tokens_per_frame + 1)
    with pytest.raises(ValueError, match="batch"):
        count_step(ReferenceStep(SMOKE, "all"), batch=0)
