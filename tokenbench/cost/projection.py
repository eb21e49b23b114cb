"""Paper-scale projection: what a given number of visual tokens costs at the paper's real backbones.

For V visual tokens and t text tokens the LLM sees S = V + t positions; the LLM's MACs of one prefill
(no lm head, full S x S attention, fvcore convention) are counted two independent ways on the
weight-free backbone of `tokenbench.cost.backbones`:

    fvcore    FlopCountAnalysis of the meta-device decoder, SDPA handle registered
    analytic  `tokenbench.cost.analytic.prefill_macs` from the published config

and must agree (they do to the MAC). Memory is analytic, matching how the paper's GPU column behaves
(`torch.cuda.max_memory_allocated` of an fp16 model): fp16 weights of LLM + vision tower + projector,
the fp16 KV cache of S positions, and fp32 logits for all S positions (LLaVA-1.5's LlamaForCausalLM,
transformers 4.31, upcasts `logits.float()` for every position).
GB here are 10^9 bytes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from .analytic import kv_cache_bytes, prefill_macs
from .backbones import PaperBackbone, get_backbone, llm_params, vision_params, weight_free_llm
from .flops import count_decoder_macs

# The one text-token count used for every paper-scale row (justified in docs/cost.md and paper.py).
PAPER_TEXT_TOKENS = 40
AGREEMENT_TOLERANCE = 1e-3  # fvcore vs analytic, relative


@dataclass(frozen=True)
class LLMProjection:
    """LLM MACs of one prefill of S = visual + text tokens at a paper backbone."""

    backbone: str
    visual_tokens: int
    text_tokens: int
    seq_len: int
    macs_fvcore: int | None  # None when the fvcore count was not requested
    macs_analytic: int

    @property
    def tmacs(self) -> float:
        """The reported number: fvcore's count when made, in 10^12 MACs ("TFLOPs" of the paper)."""
        return (self.macs_fvcore if self.macs_fvcore is not None else self.macs_analytic) / 1e12

    @property
    def disagreement(self) -> float:
        """|fvcore - analytic| / analytic (0.0 when fvcore was not run)."""
        if self.macs_fvcore is None:
            return 0.0
        return abs(self.macs_fvcore - self.macs_analytic) / self.macs_analytic


def check_seq_len(backbone: PaperBackbone, visual_tokens: int, text_tokens: int) -> int:
    """S = visual + text, validated against the backbone's context; ValueError names the problem."""
    for name, value in (("visual_tokens", visual_tokens), ("text_tokens", text_tokens)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    seq_len = visual_tokens + text_tokens
    if seq_len < 1:
        raise ValueError("the LLM needs at least one token (visual_tokens + text_tokens >= 1)")
    if seq_len > backbone.max_positions:
        raise ValueError(
            f"{visual_tokens} visual + {text_tokens} text = {seq_len} tokens exceed the "
            f"{backbone.max_positions}-position context of {backbone.llm_name} ({backbone.key})"
        )
    return seq_len


@functools.lru_cache(maxsize=256)
def _fvcore_macs(key: str, seq_len: int) -> int:
    return count_decoder_macs(weight_free_llm(key), seq_len).total


def project_llm_macs(backbone: str, visual_tokens: int, text_tokens: int = PAPER_TEXT_TOKENS,
                     *, fvcore: bool = True) -> LLMProjection:
    """Count the backbone's LLM prefill at S = visual + text both ways (fvcore optional: ~1 s for 7B)."""
    bb = get_backbone(backbone)
    seq_len = check_seq_len(bb, visual_tokens, text_tokens)
    analytic = prefill_macs(bb.shape, seq_len)
    counted = _fvcore_macs(bb.key, seq_len) if fvcore else None
    result = LLMProjection(bb.key, visual_tokens, text_tokens, seq_len, counted, analytic)
    if result.disagreement > AGREEMENT_TOLERANCE:  # a broken counter must never pass silently
        raise RuntimeError(
            f"fvcore ({counted}) and analytic ({analytic}) disagree by {result.disagreement:.3%} "
            f"for {bb.key} at S={seq_len}"
        )
    return result


@dataclass(frozen=True)
class MemoryProjection:
    """Analytic peak memory of one fp16 prefill at a paper backbone (bytes)."""

    backbone: str
    seq_len: int
    llm_weights: int
    vision_weights: int
    projector_weights: int
    kv_cache: int
    logits: int

    @property
    def weights(self) -> int:
        return self.llm_weights + self.vision_weights + self.projector_weights

    @property
    def total(self) -> int:
        return self.weights + self.kv_cache + self.logits

    @property
    def total_gb(self) -> float:
        return self.total / 1e9


def project_memory(backbone: str, seq_len: int, *, weight_bytes: int = 2, logits_bytes: int = 4,
                   logit_positions: int | None = None) -> MemoryProjection:
    """fp16 weights + fp16 KV cache of `seq_len` positions + fp32 logits (all positions by default)."""
    bb = get_backbone(backbone)
    check_seq_len(bb, seq_len, 0)
    positions = seq_len if logit_positions is None else logit_positions
    return MemoryProjection(
        backbone=bb.key,
        seq_len=seq_len,
        llm_weights=llm_params(bb.key) * weight_bytes,
        vision_weights=vision_params(bb.key) * weight_bytes,
        projector_weights=bb.projector_params() * weight_bytes,
        kv_cache=kv_cache_bytes(bb.shape, seq_len, weight_bytes),
        logits=positions * bb.shape.vocab * logits_bytes,
    )
