"""Shared test set-up: headless rendering and one CPU thread (this is a shared 2-core VM)."""

import os

os.environ["SDL_VIDEODRIVER"] = "offscreen"  # `dummy` gives black frames in highway-env

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def save_tiny_hf_llm(path, kind: str = "llama", *, layers: int = 2, vocab: int = 512, seed: int = 0):
    """A tiny random Llama / Qwen2 causal LM saved with `save_pretrained` (safetensors) to `path`."""
    from transformers import AutoModelForCausalLM, LlamaConfig, Qwen2Config

    configs = {"llama": LlamaConfig, "qwen2": Qwen2Config}
    conf = configs[kind](
        vocab_size=vocab,
        hidden_size=48,
        num_hidden_layers=layers,
        num_attention_heads=4,
        num_key_value_heads=2,
        intermediate_size=96,
        max_position_embeddings=512,
    )
    torch.manual_seed(seed)
    AutoModelForCausalLM.from_config(conf).save_pretrained(path)
    return path


@pytest.fixture
def tiny_hf_llm():
    """`save_tiny_hf_llm` as a fixture: tiny_hf_llm(path, kind, layers=..., vocab=..., seed=...)."""
    return save_tiny_hf_llm
