"""fvcore (with the SDPA handle) and the analytic model agree to the MAC on small HF decoders."""

from __future__ import annotations

import pytest
import torch
from transformers import (
    LlamaConfig,
    LlamaForCausalLM,
    PhiConfig,
    PhiForCausalLM,
    Qwen2Config,
    Qwen2ForCausalLM,
)

from tokenbench.cost.analytic import DecoderShape, param_count, prefill_macs
from tokenbench.cost.flops import count_decoder_macs, count_macs

SMALL = dict(hidden_size=128, num_hidden_layers=2, intermediate_size=344, num_attention_heads=4,
             num_key_value_heads=2, vocab_size=1000, max_position_embeddings=512)


def build(arch: str, attn: str, **overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    if arch == "llama":
        config, cls = LlamaConfig(**{**SMALL, **overrides}), LlamaForCausalLM
    else:
        config, cls = Qwen2Config(**{**SMALL, "use_sliding_window": False, **overrides}), Qwen2ForCausalLM
    config._attn_implementation = attn
    return cls(config).eval()


def test_analytic_known_answer() -> None:
    # h=128, L=2, I=344, 4 heads / 2 KV heads, S=64, worked by hand in /work/shared/docs/cost-measurement.md
    shape = DecoderShape(hidden=128, layers=2, heads=4, kv_heads=2, head_dim=32, intermediate=344, vocab=1000,
                         max_positions=512)
    assert prefill_macs(shape, 64) == 25_296_896
    assert prefill_macs(shape, 64, logit_positions=64) == 33_488_896  # + lm head on every position


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
@pytest.mark.parametrize("attn", ["eager", "sdpa"])
@pytest.mark.parametrize(("seq_len", "batch", "overrides"), [
    (64, 1, {}),
    (37, 2, {}),  # batch > 1, odd length
    # GQA 8:1 with an explicit head_dim (q = heads * head_dim != hidden)
    (50, 1, {"num_attention_heads": 8, "num_key_value_heads": 1, "head_dim": 24}),
    (29, 2, {"tie_word_embeddings": True}),  # tied embeddings do not matter without the lm head
])
def test_fvcore_equals_analytic(arch: str, attn: str, seq_len: int, batch: int, overrides: dict) -> None:
    model = build(arch, attn, **overrides)
    counted = count_decoder_macs(model, seq_len, batch)
    expected = prefill_macs(DecoderShape.from_hf_config(model.config), seq_len, batch=batch)
    assert counted.total == expected
    assert counted.uncounted_matmul_ops == []


def test_sdpa_counts_zero_without_the_handle() -> None:
    """Why the handle exists: stock fvcore drops the attention products of HF's default (SDPA) path."""
    from tokenbench.cost.flops import _fvcore

    FlopCountAnalysis = _fvcore().FlopCountAnalysis
    model = build("llama", "sdpa")
    ids = torch.zeros(1, 64, dtype=torch.long)

    class Decoder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.d = model.model

        def forward(self, x):
            return self.d(input_ids=x, use_cache=False).last_hidden_state

    stock = FlopCountAnalysis(Decoder(), (ids,))
    stock.unsupported_ops_warnings(False).uncalled_modules_warnings(False).tracer_warnings("none")
    shape = DecoderShape.from_hf_config(model.config)
    attention = shape.layers * 2 * 64 * 64 * shape.q_dim
    assert stock.total() == prefill_macs(shape, 64) - attention
    assert count_decoder_macs(model, 64).total == prefill_macs(shape, 64)


def test_gelu_mlp_phi() -> None:
    """A plain (GELU) MLP has 2 matrices; fvcore's LayerNorm counts are reported apart, not in the total."""
    config = PhiConfig(hidden_size=64, num_hidden_layers=2, intermediate_size=256, num_attention_heads=4,
                       vocab_size=300, max_position_embeddings=256)
    config._attn_implementation = "sdpa"
    model = PhiForCausalLM(config).eval()
    counted = count_decoder_macs(model, 40)
    shape = DecoderShape.from_hf_config(model.config)
    assert not shape.gated_mlp
    assert counted.total == prefill_macs(shape, 40)
    assert counted.norm_total > 0


@pytest.mark.parametrize("arch", ["llama", "qwen2"])
def test_param_count_matches_hf(arch: str) -> None:
    gqa = {"num_attention_heads": 8, "num_key_value_heads": 2}
    for overrides in ({}, {"tie_word_embeddings": True}, gqa):
        model = build(arch, "sdpa", **overrides)
        shape = DecoderShape.from_hf_config(model.config)
        assert param_count(shape) == sum(p.numel() for p in model.parameters())


def test_count_macs_per_module_and_norms() -> None:
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.LayerNorm(16), torch.nn.Linear(16, 4))
    counted = count_macs(net, (torch.zeros(3, 8),))
    assert counted.module("0") == 3 * 8 * 16
    assert counted.module("2") == 3 * 16 * 4
    assert counted.total == 3 * 8 * 16 + 3 * 16 * 4  # the LayerNorm is not matmul-type work
    assert counted.norm_total == 5 * 3 * 16


def test_bad_input_is_named() -> None:
    model = build("llama", "sdpa")
    with pytest.raises(ValueError, match="seq_len"):
        count_decoder_macs(model, 0)
    with pytest.raises(ValueError, match="batch"):
        count_decoder_macs(model, 8, batch=0)
    with pytest.raises(TypeError, match="tuple"):
        count_macs(model, [torch.zeros(1, 4, dtype=torch.long)])
    shape = DecoderShape.from_hf_config(model.config)
    with pytest.raises(ValueError, match="logit_positions"):
        prefill_macs(shape, 8, logit_positions=9)
    with pytest.raises(ValueError, match="kv_heads"):
        DecoderShape(hidden=64, layers=1, heads=6, kv_heads=4, head_dim=16, intermediate=8, vocab=8,
                     max_positions=8)
    with pytest.raises(ValueError, match="model_type"):
        DecoderShape.from_hf_config(type("C", (), {"model_type": "gpt2"})())
