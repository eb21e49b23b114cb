"""Closed-form cost of one prefill forward of a decoder-only LLM: MACs, parameters, KV cache, memory.

The counting convention is fvcore's (one fused multiply-add = 1 MAC; "FLOPs" = 2 x MAC is shown beside
it). For a prefill of S positions at batch B, with q = heads * head_dim, kv = kv_heads * head_dim and
m = 3 matrices for a SwiGLU MLP (2 for a GELU MLP):

    MACs(S) = B * ( L * [ S*h*(q + 2*kv)   + S*q*h   + m*S*h*I   + 2*S^2*q ]  +  P*h*V )
                          q, k, v proj.      o proj.   MLP         Q K^T and A V, full S x S square

where P is the number of positions that get logits (0: no lm head, our convention; 1: `generate`;
S: HF default). Not counted, as fvcore does not count them: norms, RoPE, softmax, SiLU/GELU, residual
adds, biases (Qwen2's q/k/v bias) and the embedding lookup; they are < 0.3% at these sizes. GQA is
counted at full query heads (the K/V heads are repeated before the products), and no causal halving
is applied (HF eager and SDPA both compute the full square's worth of products in fvcore's count).
This formula agrees with fvcore (with the SDPA handle of `tokenbench.cost.flops`) to the MAC on HF
Llama and Qwen2 (tests/cost/test_flops_agree.py). Reference: /work/shared/docs/cost-measurement.md §2.

Memory (bytes): weights = params * bytes; KV cache = 2 * L * kv * S * bytes * B; the transient is the
*largest* single phase (logits, MLP, eager attention scores), not their sum.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# HF model types whose MLP is gated (SwiGLU: gate, up, down) vs plain (fc1, GELU, fc2).
_GATED_MLP_TYPES = frozenset({"llama", "qwen2", "qwen3", "mistral"})
_PLAIN_MLP_TYPES = frozenset({"phi"})


@dataclass(frozen=True)
class DecoderShape:
    """The shape numbers of a decoder-only LLM that its cost depends on."""

    hidden: int  # h
    layers: int  # L
    heads: int
    kv_heads: int
    head_dim: int  # explicit: q = heads * head_dim need not equal h
    intermediate: int  # I
    vocab: int  # V
    max_positions: int  # the context length the model was trained for
    gated_mlp: bool = True  # SwiGLU (3 matrices) vs GELU (2 matrices)
    qkv_bias: bool = False  # parameters only: fvcore and this model do not count bias MACs
    mlp_bias: bool = False
    tied_embeddings: bool = False  # lm head shares the embedding matrix (parameters only)
    norm_params_per_layer: int = 2  # RMSNorm weights per layer, in units of h (LayerNorm: 4 = w + b)
    final_norm_params: int = 1

    def __post_init__(self) -> None:
        for name in ("hidden", "layers", "heads", "kv_heads", "head_dim", "intermediate", "vocab",
                     "max_positions"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"DecoderShape.{name} must be a positive int, got {value!r}")
        if self.heads % self.kv_heads:
            raise ValueError(f"heads={self.heads} must be a multiple of kv_heads={self.kv_heads} (GQA)")

    @property
    def q_dim(self) -> int:
        return self.heads * self.head_dim

    @property
    def kv_dim(self) -> int:
        return self.kv_heads * self.head_dim

    @property
    def mlp_matrices(self) -> int:
        return 3 if self.gated_mlp else 2

    @classmethod
    def from_hf_config(cls, config: Any) -> DecoderShape:
        """Read the shape from a transformers config (Llama, Qwen2, Mistral, ... or a GELU-MLP Phi)."""
        model_type = getattr(config, "model_type", "")
        if model_type in _GATED_MLP_TYPES:
            gated = True
        elif model_type in _PLAIN_MLP_TYPES:
            gated = False
        else:
            raise ValueError(
                f"DecoderShape.from_hf_config: unsupported model_type {model_type!r} "
                f"(known: {', '.join(sorted(_GATED_MLP_TYPES | _PLAIN_MLP_TYPES))})"
            )
        heads = config.num_attention_heads
        head_dim = getattr(config, "head_dim", None) or config.hidden_size // heads
        kv_heads = getattr(config, "num_key_value_heads", None) or heads
        # Qwen2 always has q/k/v biases (its config has no `attention_bias` field); Phi has them too.
        qkv_bias = bool(getattr(config, "attention_bias", model_type in ("qwen2", "phi")))
        return cls(
            hidden=config.hidden_size,
            layers=config.num_hidden_layers,
            heads=heads,
            kv_heads=kv_heads,
            head_dim=head_dim,
            intermediate=config.intermediate_size,
            vocab=config.vocab_size,
            max_positions=getattr(config, "max_position_embeddings", 1 << 30),
            gated_mlp=gated,
            qkv_bias=qkv_bias,
            mlp_bias=bool(getattr(config, "mlp_bias", False)),
            tied_embeddings=bool(getattr(config, "tie_word_embeddings", False)),
        )


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def linear_macs_per_token(shape: DecoderShape) -> int:
    """`a`: MACs per position of all projections and the MLP, summed over layers (no lm head)."""
    h = shape.hidden
    attention = h * (shape.q_dim + 2 * shape.kv_dim) + shape.q_dim * h
    return shape.layers * (attention + shape.mlp_matrices * h * shape.intermediate)


def attention_macs_coefficient(shape: DecoderShape) -> int:
    """`b`: MACs per S^2 of Q K^T and A V over all layers (full square, query heads)."""
    return 2 * shape.layers * shape.q_dim


def prefill_macs(shape: DecoderShape, seq_len: int, batch: int = 1, logit_positions: int = 0) -> int:
    """MACs of one prefill forward of `seq_len` positions (see the module docstring)."""
    _check_positive("seq_len", seq_len)
    _check_positive("batch", batch)
    if not 0 <= logit_positions <= seq_len:
        raise ValueError(f"logit_positions must be in [0, seq_len={seq_len}], got {logit_positions}")
    s = seq_len
    core = linear_macs_per_token(shape) * s + attention_macs_coefficient(shape) * s * s
    return batch * (core + logit_positions * shape.hidden * shape.vocab)


def param_count(shape: DecoderShape, with_lm_head: bool = True) -> int:
    """Parameters of the causal LM (embedding, layers, final norm, and the lm head unless tied).

    Exact for Llama / Mistral / Qwen2 (tested against HF); for Phi it omits the o-proj and lm-head
    biases and counts its LayerNorms as RMSNorms (a few hundred thousand parameters).
    """
    h = shape.hidden
    attn = h * (shape.q_dim + 2 * shape.kv_dim) + shape.q_dim * h
    if shape.qkv_bias:
        attn += shape.q_dim + 2 * shape.kv_dim
    mlp = shape.mlp_matrices * h * shape.intermediate
    if shape.mlp_bias:
        mlp += (shape.mlp_matrices - 1) * shape.intermediate + h
    layer = attn + mlp + shape.norm_params_per_layer * h
    total = shape.vocab * h + shape.layers * layer + shape.final_norm_params * h
    if with_lm_head and not shape.tied_embeddings:
        total += shape.vocab * h
    return total


def kv_cache_bytes(shape: DecoderShape, seq_len: int, bytes_per_value: int, batch: int = 1) -> int:
    """Bytes of the K and V caches after a prefill of `seq_len` positions."""
    return 2 * shape.layers * shape.kv_dim * seq_len * bytes_per_value * batch


@dataclass(frozen=True)
class TransientBytes:
    """The largest short-lived buffers of one prefill forward, phase by phase (bytes)."""

    logits: int
    mlp: int
    attention: int

    @property
    def largest(self) -> int:
        return max(self.logits, self.mlp, self.attention)


def transient_bytes(
    shape: DecoderShape,
    seq_len: int,
    bytes_per_value: int,
    *,
    logit_positions: int = 0,
    logits_bytes: int = 4,
    eager_attention: bool = False,
    batch: int = 1,
) -> TransientBytes:
    """Largest buffers per phase: logits (fp32 when upcast), MLP (m*S*I), eager attention scores.

    SDPA/flash attention keeps O(S*h) extra; eager attention holds the scores and the probabilities
    (2*heads*S^2) plus an S^2 mask.
    """
    s = seq_len
    logits = batch * logit_positions * shape.vocab * logits_bytes
    mlp = batch * shape.mlp_matrices * s * shape.intermediate * bytes_per_value
    if eager_attention:
        attention = batch * (2 * shape.heads * s * s + s * s) * bytes_per_value
    else:
        attention = batch * 4 * s * shape.q_dim * bytes_per_value  # q, k, v, out of one layer
    return TransientBytes(logits=logits, mlp=mlp, attention=attention)
