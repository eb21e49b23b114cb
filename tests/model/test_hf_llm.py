"""`--llm PATH`: any local HF causal LM (tiny random Llama and Qwen2 saved with save_pretrained)."""

import pytest
import torch
from transformers import AutoModelForCausalLM, LlamaConfig, Qwen2Config

from tokenbench.model import build_mllm
from tokenbench.model.llm import load_hf_llm
from tokenbench.profiles import get_profile

P = get_profile("smoke")


def save_tiny(kind: str, path, vocab: int = 512):
    common = dict(
        vocab_size=vocab,
        hidden_size=48,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        intermediate_size=96,
        max_position_embeddings=512,
    )
    conf = LlamaConfig(**common) if kind == "llama" else Qwen2Config(**common)
    torch.manual_seed(0)
    AutoModelForCausalLM.from_config(conf).save_pretrained(path)
    return path


@pytest.mark.parametrize("kind", ["llama", "qwen2"])
def test_local_checkpoint_is_loaded_frozen_and_drives(kind, tmp_path):
    path = save_tiny(kind, tmp_path / kind)
    model = build_mllm(P, "storm", llm_path=path)
    assert model.llm.config.model_type == kind
    assert model.hidden == 48 and model.projector.net[-1].out_features == 48
    assert model.reducer.text_dim == 48
    assert not any(p.requires_grad for p in model.llm.parameters())
    assert model.llm_tag.startswith(f"hf-{kind}-")
    with torch.inference_mode():
        wp = model.stream_step(**model.example_inputs())
    assert wp.shape == (1, 10, 2) and torch.isfinite(wp).all()


def test_checkpoint_too_small_for_the_tokenizer_is_refused(tmp_path):
    path = save_tiny("llama", tmp_path / "small", vocab=64)
    with pytest.raises(ValueError, match="embedding table"):
        build_mllm(P, "all", llm_path=path)


def test_pickled_or_missing_checkpoints_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_hf_llm(tmp_path)
    path = save_tiny("llama", tmp_path / "bin")
    for f in path.glob("*.safetensors"):
        f.unlink()
    (path / "pytorch_model.bin").write_bytes(b"not loaded")
    with pytest.raises(FileNotFoundError, match="safetensors"):
        load_hf_llm(path)
