"""Shared test set-up: headless rendering and one CPU thread (this is a shared 2-core VM)."""

import importlib.util
import os
from pathlib import Path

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


SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def import_script(name: str):
    """scripts/<name>.py as a fresh module, loaded from its file (the scripts are no package)."""
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_script():
    """`import_script` as a fixture: load_script("run_spread") -> the module scripts/run_spread.py."""
    return import_script
