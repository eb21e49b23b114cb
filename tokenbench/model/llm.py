"""The LLM backbone: a Hugging Face decoder-only causal LM (Llama by default), with SDPA attention.

Two sources (SToRM §III-B "LLM"; the paper uses frozen LLaVA-7B / TinyLLaVA):

* `build_proxy_llm(LLMConfig)`: a small Llama (or Qwen2) built from the profile's config, randomly
  initialised. tokenbench trains it on the driving task with all tokens (stage 2) and freezes it: the
  stand-in for language pretraining, which cannot be downloaded here.
* `load_hf_llm(path)`: any local Hugging Face causal-LM checkpoint (Llama and Qwen2 families at least),
  `from_pretrained(local_files_only=True, use_safetensors=True)`, frozen from the start.

`run_decoder(llm, inputs_embeds, position_ids)` runs the decoder stack without the LM head and returns
the last hidden states [B, S, H]: the waypoint head reads hidden states, not logits.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn
from transformers import AutoConfig, AutoModelForCausalLM, LlamaConfig, PreTrainedModel, Qwen2Config

from tokenbench.profiles import LLMConfig


def proxy_config(cfg: LLMConfig):
    """The transformers config for a proxy LLM (SDPA attention, fp32)."""
    common = dict(
        vocab_size=cfg.vocab,
        hidden_size=cfg.hidden,
        num_hidden_layers=cfg.layers,
        num_attention_heads=cfg.heads,
        num_key_value_heads=cfg.kv_heads,
        intermediate_size=cfg.intermediate,
        max_position_embeddings=cfg.max_positions,
        tie_word_embeddings=False,
        pad_token_id=0,
        bos_token_id=2,
        eos_token_id=3,
    )
    if cfg.arch == "llama":
        conf = LlamaConfig(**common)
    elif cfg.arch == "qwen2":
        conf = Qwen2Config(**common, use_sliding_window=False)
    else:
        raise ValueError(f"unknown proxy LLM arch {cfg.arch!r} (choose llama or qwen2)")
    conf._attn_implementation = "sdpa"
    return conf


def build_proxy_llm(cfg: LLMConfig, seed: int = 0) -> PreTrainedModel:
    conf = proxy_config(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return AutoModelForCausalLM.from_config(conf, attn_implementation="sdpa")


def load_hf_llm(path: Path | str) -> PreTrainedModel:
    """Load a local HF causal LM checkpoint (safetensors only; nothing downloaded) and freeze it."""
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"--llm {path}: no config.json there (expected a save_pretrained folder)")
    if not any(path.glob("*.safetensors")):
        raise FileNotFoundError(
            f"--llm {path}: no *.safetensors weights (pickled .bin checkpoints are refused)"
        )
    conf = AutoConfig.from_pretrained(str(path), local_files_only=True)
    llm = AutoModelForCausalLM.from_pretrained(
        str(path),
        config=conf,
        local_files_only=True,
        use_safetensors=True,
        attn_implementation="sdpa",
        dtype=torch.float32,
    )
    return freeze(llm)


def freeze(module: nn.Module) -> nn.Module:
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def decoder_of(llm: PreTrainedModel) -> nn.Module:
    """The decoder stack (embeddings + layers + final norm) without the LM head."""
    return llm.get_decoder() if hasattr(llm, "get_decoder") else llm.base_model


def decoder_layers(llm: PreTrainedModel) -> nn.ModuleList:
    layers = getattr(decoder_of(llm), "layers", None)
    if layers is None:
        raise ValueError(f"{type(llm).__name__}: cannot find the decoder layers (.model.layers)")
    return layers


def hidden_size(llm: PreTrainedModel) -> int:
    return int(llm.config.hidden_size)


def run_decoder(
    llm: PreTrainedModel, inputs_embeds: Tensor, position_ids: Tensor, attention_mask: Tensor | None = None
) -> Tensor:
    """inputs_embeds [B, S, H], position_ids [B, S] long, attention_mask [B, S] -> hidden states [B, S, H].

    An explicit 2-D attention mask is always passed (all ones if none is given): without one, transformers
    reads position_ids that do not step by exactly 1 as *packed sequences* and masks attention across each
    jump — and a reduced token set's positions (source indices) jump, so the text would no longer see the
    visual tokens. The sequence is [visual ; text] with the text right-padded, so padding only ever comes
    after the position the head reads.
    """
    if attention_mask is None:
        attention_mask = torch.ones(inputs_embeds.shape[:2], dtype=torch.long, device=inputs_embeds.device)
    out = decoder_of(llm)(
        inputs_embeds=inputs_embeds,
        position_ids=position_ids,
        attention_mask=attention_mask.long(),
        use_cache=False,
    )
    return out.last_hidden_state


def llm_identity(llm: PreTrainedModel) -> dict:
    """What a checkpoint trained on top of this LLM depends on (its config), for config hashes."""
    conf = llm.config.to_dict()
    keep = (
        "model_type",
        "hidden_size",
        "num_hidden_layers",
        "num_attention_heads",
        "num_key_value_heads",
        "intermediate_size",
        "vocab_size",
        "rope_theta",
        "rope_parameters",
        "name_or_path",
    )
    return json.loads(json.dumps({k: conf.get(k) for k in keep}, default=str))
