"""Our reproduction of the cost columns of SToRM's Table I (/work/shared/paper/storm.tex, "tab:main_result").

The paper reports TFLOPs, peak memory (GB) and FPS on one RTX 4090 for two backbones and three rows each.
It does not state its counting convention; the one that reproduces its 120-token rows is fvcore's
(1 fused multiply-add = 1 "FLOP"), one prefill forward, LLM only without lm head, full S x S attention,
S = visual + text tokens, with ONE text-token count for every row (`PAPER_TEXT_TOKENS` = 40; see
docs/cost.md for why, and `--text-tokens` to try others). Two rows contain stated or unstated extra
modules: the SToRM rows include its importance predictor, 2.1 GFLOPs by the paper's Table IV (subtracted
before comparing), the LMDrive rows an unstated Q-Former cost (nothing subtracted).

The all-token rows cannot be reached by a single prefill of these backbones at the stated token counts:
the quotient F(3000 + t) / F(120 + t) of the 7B count is largest at t = 0 (27.9x), below the paper's
30.80 / 1.02 = 30.2x, so no text length fits both rows; `ratio_checks` computes this from the formula.
Memory is the analytic fp16 model of `tokenbench.cost.projection`. FPS needs a GPU: it is filled only
from a results file of scripts/gpu_paper_scale.py (and was not measured in this repository's runs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .analytic import attention_macs_coefficient, linear_macs_per_token, prefill_macs
from .backbones import get_backbone
from .projection import PAPER_TEXT_TOKENS, project_llm_macs, project_memory

TOLERANCE = 0.03  # the 3% target for the 120-token TFLOPs rows


@dataclass(frozen=True)
class PaperRow:
    """One row of Table I's cost columns, as printed in the paper."""

    backbone: str
    method: str
    visual_tokens: int
    tflops: float
    memory_gb: float
    fps: float
    stated_extra_tflops: float = 0.0  # non-LLM module cost the paper itself states is in the row
    note: str = ""
    unstated_module_cost: bool = False  # the row's TFLOPs include a module cost the paper does not state

    @property
    def llm_tflops(self) -> float:
        """The row's LLM share: the printed value minus the module cost the paper states."""
        return self.tflops - self.stated_extra_tflops


_QFORMER = "incl. an unstated Q-Former cost"
_PREDICTOR = 2.1e-3  # SToRM's MLP-Mixer predictor with window, 2.1 GFLOPs (paper Table IV)
TABLE_I: tuple[PaperRow, ...] = (
    PaperRow("llava-1.5-7b", "All-token LMDrive", 3000, 30.80, 16.20, 4),
    PaperRow("llava-1.5-7b", "LMDrive (Q-Former)", 120, 1.04, 14.10, 24, note=_QFORMER,
             unstated_module_cost=True),
    PaperRow("llava-1.5-7b", "SToRM", 120, 1.02, 14.10, 25, _PREDICTOR, note="incl. the 2.1 G predictor"),
    PaperRow("tinyllava-1.5b", "All-token LMDrive", 1800, 2.65, 3.70, 6),
    PaperRow("tinyllava-1.5b", "LMDrive (Q-Former)", 120, 0.18, 3.30, 34, note=_QFORMER,
             unstated_module_cost=True),
    PaperRow("tinyllava-1.5b", "SToRM", 120, 0.16, 3.30, 36, _PREDICTOR, note="incl. the 2.1 G predictor"),
)


@dataclass(frozen=True)
class ReproducedRow:
    row: PaperRow
    text_tokens: int
    seq_len: int
    tmacs_fvcore: float
    tmacs_analytic: float
    memory_gb: float
    gpu_fps: float | None = None
    gpu_memory_gb: float | None = None
    gpu_device: str | None = None

    @property
    def tflops_error(self) -> float:
        """Relative error of our LLM count vs the row's LLM share."""
        return self.tmacs_fvcore / self.row.llm_tflops - 1

    @property
    def memory_error(self) -> float:
        return self.memory_gb / self.row.memory_gb - 1

    @property
    def status(self) -> str:
        if self.row.visual_tokens > 120:
            return "not reachable by one prefill (see ratio check)"
        if self.row.unstated_module_cost and abs(self.tflops_error) > TOLERANCE:
            return "NOT reproduced; row has an unstated Q-Former cost"
        return "reproduced (<=3%)" if abs(self.tflops_error) <= TOLERANCE else "NOT reproduced"

    def to_dict(self) -> dict[str, Any]:
        return {
            "backbone": self.row.backbone, "method": self.row.method, "visual_tokens": self.row.visual_tokens,
            "text_tokens": self.text_tokens, "seq_len": self.seq_len,
            "paper_tflops": self.row.tflops, "paper_llm_tflops": self.row.llm_tflops,
            "ours_tmacs_fvcore": self.tmacs_fvcore, "ours_tmacs_analytic": self.tmacs_analytic,
            "ours_2x_mac_tflops": 2 * self.tmacs_fvcore, "tflops_error": self.tflops_error,
            "paper_memory_gb": self.row.memory_gb, "ours_memory_gb": self.memory_gb,
            "memory_error": self.memory_error, "paper_fps": self.row.fps, "gpu_fps": self.gpu_fps,
            "gpu_memory_gb": self.gpu_memory_gb, "gpu_device": self.gpu_device, "status": self.status,
            "note": self.row.note,
        }


def _gpu_lookup(gpu_results: dict[str, Any] | None, backbone: str, visual: int) -> dict[str, Any] | None:
    if not gpu_results:
        return None
    for entry in gpu_results.get("results", []):
        if entry.get("backbone") == backbone and entry.get("paper_visual_tokens") == visual:
            return entry
    return None


def reproduce_table(text_tokens: int = PAPER_TEXT_TOKENS,
                    gpu_results: dict[str, Any] | None = None) -> list[ReproducedRow]:
    """Every Table I row next to our count (fvcore and analytic), analytic memory, and GPU FPS if given."""
    out = []
    for row in TABLE_I:
        proj = project_llm_macs(row.backbone, row.visual_tokens, text_tokens)
        mem = project_memory(row.backbone, proj.seq_len)
        gpu = _gpu_lookup(gpu_results, row.backbone, row.visual_tokens)
        out.append(ReproducedRow(
            row=row, text_tokens=text_tokens, seq_len=proj.seq_len,
            tmacs_fvcore=proj.macs_fvcore / 1e12, tmacs_analytic=proj.macs_analytic / 1e12,
            memory_gb=mem.total_gb,
            gpu_fps=None if gpu is None else gpu.get("fps"),
            gpu_memory_gb=None if gpu is None else gpu.get("max_memory_allocated_gb"),
            gpu_device=None if gpu is None else (gpu_results or {}).get("device"),
        ))
    return out


# Our reducer standing for each reduced row's method (for the "with our reducer's own cost" view).
OUR_REDUCER = {"SToRM": "storm", "LMDrive (Q-Former)": "qformer"}


@dataclass(frozen=True)
class WithOurReducer:
    """A reduced row recomputed as our LLM count + our reducer's declared macs() at the paper geometry."""

    backbone: str
    method: str
    reducer: str
    reducer_gmacs: float
    total_tmacs: float
    paper_tflops: float
    geometry: tuple[int, int, int]  # T, N, D the reducer was counted at

    @property
    def error(self) -> float:
        return self.total_tmacs / self.paper_tflops - 1


def with_our_reducers(text_tokens: int = PAPER_TEXT_TOKENS) -> list[WithOurReducer]:
    """Reduced rows plus our registered reducer's macs() at the `paper` profile's T, N, D."""
    import reducers

    from ..profiles import get_profile

    geo = get_profile("paper")
    out = []
    for row in TABLE_I:
        rid = OUR_REDUCER.get(row.method)
        if rid is None or rid not in reducers.available():
            continue
        hidden = get_backbone(row.backbone).shape.hidden
        reducer = reducers.create(rid, budget=row.visual_tokens, dim=geo.dim, frames=geo.frames,
                                  tokens_per_frame=geo.tokens_per_frame, text_dim=hidden)
        macs = reducer.macs(geo.frames, geo.tokens_per_frame, geo.dim)
        llm = project_llm_macs(row.backbone, row.visual_tokens, text_tokens).macs_fvcore
        out.append(WithOurReducer(row.backbone, row.method, rid, macs / 1e9, (llm + macs) / 1e12, row.tflops,
                                  (geo.frames, geo.tokens_per_frame, geo.dim)))
    return out


@dataclass(frozen=True)
class RatioCheck:
    """Can one prefill of this backbone give both the all-token and the 120-token row?"""

    backbone: str
    all_tokens: int
    reduced_tokens: int
    paper_ratio: float  # all-token row / SToRM row
    max_ratio: float  # F(all) / F(reduced) at t = 0, the largest any text length allows
    ratio_at_text: float  # the same at t = text_tokens
    text_tokens: int
    seq_len_for_paper_all: int  # S at which our count equals the paper's all-token row
    context: int

    @property
    def ratio_reachable(self) -> bool:
        return self.paper_ratio <= self.max_ratio

    @property
    def length_reachable(self) -> bool:
        return self.seq_len_for_paper_all <= self.context


def _seq_len_for(backbone: str, target_macs: float) -> int:
    """Smallest S with prefill_macs(S) >= target: solve b S^2 + a S - target = 0."""
    shape = get_backbone(backbone).shape
    a, b = linear_macs_per_token(shape), attention_macs_coefficient(shape)
    return math.ceil((-a + math.sqrt(a * a + 4 * b * target_macs)) / (2 * b))


def ratio_checks(text_tokens: int = PAPER_TEXT_TOKENS) -> list[RatioCheck]:
    out = []
    for backbone in ("llava-1.5-7b", "tinyllava-1.5b"):
        rows = [r for r in TABLE_I if r.backbone == backbone]
        full = next(r for r in rows if r.method.startswith("All-token"))
        storm = next(r for r in rows if r.method == "SToRM")
        bb = get_backbone(backbone)

        def f(s: int, bb=bb) -> int:
            return prefill_macs(bb.shape, s)

        out.append(RatioCheck(
            backbone=backbone, all_tokens=full.visual_tokens, reduced_tokens=storm.visual_tokens,
            paper_ratio=full.tflops / storm.tflops,
            max_ratio=f(full.visual_tokens) / f(storm.visual_tokens),
            ratio_at_text=f(full.visual_tokens + text_tokens) / f(storm.visual_tokens + text_tokens),
            text_tokens=text_tokens, seq_len_for_paper_all=_seq_len_for(backbone, full.tflops * 1e12),
            context=bb.max_positions,
        ))
    return out
