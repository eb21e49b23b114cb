"""MAC counts by fvcore (FlopCountAnalysis), with the handle it lacks for scaled-dot-product attention.

fvcore traces the module with TorchScript and counts matmul-type ops (linear, matmul, bmm, einsum,
conv, ...) in MACs (one fused multiply-add = 1), ignoring biases. Out of the box it counts
`aten::scaled_dot_product_attention` as 0 — the default attention of HF Llama/Qwen2 and of
nn.MultiheadAttention — so every count here registers `sdpa_macs` (B * heads * Sq * Sk * (d + dv),
the full Sq x Sk square, like eager attention's two matmuls). fvcore also counts norm layers
(LayerNorm 5 per element, BatchNorm, GroupNorm); our convention is matmul-type work only, so those are
reported apart (`MacCount.norm_total`) and left out of `total`.

HF models are traced with `use_cache=False` (a DynamicCache output cannot be traced) and counted on
the decoder (`causal_lm.model`), i.e. without the lm head. A module on `device="meta"` is counted
without any weights (fvcore's trace makes HF skip the `.item()` checks that fail on meta in HF 5.x),
which is how the 7B backbones are counted (`tokenbench.cost.projection`).
See /work/shared/docs/cost-measurement.md §1.
"""

from __future__ import annotations

import math
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

SDPA_OP = "aten::scaled_dot_product_attention"
# fvcore operator names (keys of `by_operator`) that are normalisation, not matmul-type work.
NORM_OPERATORS = frozenset({"layer_norm", "batch_norm", "group_norm", "instance_norm"})
# Operators that fvcore counts but that are neither matmuls nor norms (resampling, pooling).
RESAMPLE_OPERATORS = frozenset({"upsample_nearest2d", "upsample_bilinear2d", "adaptive_avg_pool2d",
                                "grid_sampler"})
# Substrings of an unsupported aten op that mean "this op does multiply-accumulates fvcore missed".
_MATMUL_LIKE = ("mm", "matmul", "conv", "attention", "einsum", "linear", "bmm", "tensordot")


def _fvcore():
    """Import fvcore quietly: its module-level `torch.jit.script` calls warn (deprecated in torch 2.13)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import fvcore.nn
        import fvcore.nn.jit_handles
    return fvcore.nn


def sdpa_macs(inputs: list[Any], outputs: list[Any]) -> int:
    """fvcore handle for aten::scaled_dot_product_attention: MACs of Q K^T plus A V (full square).

    Uses the query's leading dims [B, heads] so GQA (K/V with fewer heads, `enable_gqa`) is counted
    at the query heads, exactly like eager attention after `repeat_kv`.
    """
    get_shape = _fvcore().jit_handles.get_shape
    q_shape, k_shape, v_shape = (get_shape(x) for x in inputs[:3])
    *lead, sq, d = q_shape
    sk, dv = k_shape[-2], v_shape[-1]
    return math.prod(lead) * sq * sk * (d + dv)


@dataclass
class MacCount:
    """An fvcore count: matmul-type MACs in total and per module (dotted names, "" = root)."""

    total: int
    by_module: dict[str, int]
    by_operator: dict[str, int]
    norm_total: int = 0
    unsupported: Counter = field(default_factory=Counter)

    @property
    def uncounted_matmul_ops(self) -> list[str]:
        """Unsupported ops whose names suggest multiply-accumulates that fvcore counted as 0."""
        return sorted(op for op in self.unsupported if any(s in op.lower() for s in _MATMUL_LIKE))

    def module(self, name: str) -> int:
        """MACs of the module `name` and its children (0 if it never ran)."""
        return self.by_module.get(name, 0)


def _matmul_only(counter: Counter) -> int:
    return sum(v for op, v in counter.items() if op not in NORM_OPERATORS and op not in RESAMPLE_OPERATORS)


def count_macs(module: nn.Module, inputs: tuple[Any, ...]) -> MacCount:
    """Trace `module(*inputs)` with fvcore (SDPA handle registered) and return its matmul-type MACs."""
    FlopCountAnalysis = _fvcore().FlopCountAnalysis

    if not isinstance(inputs, tuple):
        raise TypeError(f"count_macs needs a tuple of positional inputs, got {type(inputs).__name__}")
    analysis = FlopCountAnalysis(module, inputs).set_op_handle(SDPA_OP, sdpa_macs)
    analysis.unsupported_ops_warnings(False).uncalled_modules_warnings(False).tracer_warnings("none")
    with warnings.catch_warnings():
        # TorchScript tracing warns about data-dependent Python control flow (top-k reducers etc.);
        # the count of this one trace is what we want, so the warnings are noise here.
        warnings.simplefilter("ignore")
        per_module = analysis.by_module_and_operator()
        by_operator = dict(analysis.by_operator())
        unsupported = Counter(analysis.unsupported_ops())
    root = per_module.get("", Counter())
    return MacCount(
        total=_matmul_only(root),
        by_module={name: _matmul_only(ops) for name, ops in per_module.items()},
        by_operator=by_operator,
        norm_total=sum(v for op, v in root.items() if op in NORM_OPERATORS),
        unsupported=unsupported,
    )


class _DecoderHidden(nn.Module):
    """Calls an HF decoder (no lm head) without a cache and returns the last hidden state."""

    def __init__(self, decoder: nn.Module) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, input_ids: Tensor) -> Tensor:
        return self.decoder(input_ids=input_ids, use_cache=False).last_hidden_state


def hf_decoder(causal_lm: nn.Module) -> nn.Module:
    """The decoder stack of an HF causal LM (`.model`), i.e. everything but the lm head."""
    decoder = getattr(causal_lm, "model", None)
    if decoder is None and hasattr(causal_lm, "get_decoder"):
        decoder = causal_lm.get_decoder()
    if not isinstance(decoder, nn.Module):
        raise TypeError(f"{type(causal_lm).__name__} has no decoder (`.model`); pass an HF causal LM")
    return decoder


def count_decoder_macs(causal_lm: nn.Module, seq_len: int, batch: int = 1) -> MacCount:
    """fvcore MACs of one prefill of `seq_len` tokens through the decoder of an HF causal LM.

    No lm head, `use_cache=False`; works on real, meta (weight-free) and any-dtype models.
    """
    if not isinstance(seq_len, int) or seq_len < 1:
        raise ValueError(f"seq_len must be a positive int, got {seq_len!r}")
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    decoder = hf_decoder(causal_lm)
    device = next(decoder.parameters()).device
    input_ids = torch.zeros(batch, seq_len, dtype=torch.long, device=device)
    was_training = decoder.training
    decoder.eval()
    try:
        return count_macs(_DecoderHidden(decoder), (input_ids,))
    finally:
        decoder.train(was_training)
