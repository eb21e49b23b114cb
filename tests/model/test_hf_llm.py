"""`--llm PATH`: any local HF causal LM (tiny random Llama and Qwen2 saved with save_pretrained)."""

import pytest
import torch

from tokenbench.model import build_mllm
from tokenbench.model.llm import load_hf_llm
from tokenbench.profiles import get_profile

P = get_profile("smoke")


@pytest.mark.parametrize("kind", ["llama", "qwen2"])
def test_local_checkpoint_is_loaded_frozen_and_drives(kind, tmp_path, tiny_hf_llm):
    path = tiny_hf_llm(tmp_path / kind, kind)
    model = build_mllm(P, "storm", llm_path=path)
    assert model.llm.config.model_type == kind
    assert model.hidden == 48 and model.projector.net[-1].out_features == 48
    assert model.reducer.text_dim == 48
    assert not any(p.requires_grad for p in model.llm.parameters())
    assert model.llm_tag.startswith(f"hf-{kind}-")
    with torch.inference_mode():
        wp = model.stream_step(**model.example_inputs())
    assert wp.shape == (1, 10, 2) and torch.isfinite(wp).all()


def test_checkpoint_too_small_for_the_tokenizer_is_refused(tmp_path, tiny_hf_llm):
    path = tiny_hf_llm(tmp_path / "small", "llama", vocab=64)
    with pytest.raises(ValueError, match="embedding table"):
        build_mllm(P, "all", llm_path=path)


def test_pickled_or_missing_checkpoints_are_refused(tmp_path, tiny_hf_llm):
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_hf_llm(tmp_path)
    path = tiny_hf_llm(tmp_path / "bin", "llama")
    for f in path.glob("*.safetensors"):
        f.unlink()
    (path / "pytorch_model.bin").write_bytes(b"not loaded")
    with pytest.raises(FileNotFoundError, match="safetensors"):
        load_hf_llm(path)
