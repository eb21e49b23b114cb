"""The paper's real backbones, from their published configs, built without weights (device="meta").

SToRM's Table I (/work/shared/paper/storm.tex) reports two MLLM scales:

    "LLaVA (7B)"        LLaVA-1.5-7B: LLM Vicuna-7B-v1.5 = the Llama-2-7B architecture, CLIP ViT-L/14-336
                        vision tower, mlp2x_gelu projector
    "TinyLLaVA (1.5B)"  bczhou/TinyLLaVA-1.5B: LLM TinyLlama-1.1B, SigLIP so400m-patch14-384 vision tower,
                        mlp2x_gelu projector

The numbers below are copied from the configs named in each `source` (nothing is downloaded at run
time). Models are built on the meta device: shapes and parameter counts are exact, no memory is used.
The vision towers only matter for the weight bytes of the memory column (the FLOP convention counts the
LLM alone); note that LMDrive, the paper's base system, feeds the LLM from its own driving encoder, not
from these towers, so the tower's share of the memory column is an assumption stated in docs/cost.md.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from .analytic import DecoderShape


@dataclass(frozen=True)
class VisionTower:
    """A ViT vision tower in HF terms (CLIPVisionModel or SiglipVisionModel)."""

    name: str
    family: str  # "clip" or "siglip"
    hidden: int
    intermediate: int
    layers: int
    heads: int
    image_size: int
    patch_size: int
    source: str

    def hf_config(self) -> Any:
        from transformers import CLIPVisionConfig, SiglipVisionConfig

        cls = {"clip": CLIPVisionConfig, "siglip": SiglipVisionConfig}[self.family]
        return cls(hidden_size=self.hidden, intermediate_size=self.intermediate,
                   num_hidden_layers=self.layers, num_attention_heads=self.heads,
                   image_size=self.image_size, patch_size=self.patch_size)

    def build(self, device: str | torch.device = "meta") -> nn.Module:
        from transformers import CLIPVisionModel, SiglipVisionModel

        cls = {"clip": CLIPVisionModel, "siglip": SiglipVisionModel}[self.family]
        with torch.device(device):
            return cls(self.hf_config()).eval()

    @property
    def patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass(frozen=True)
class PaperBackbone:
    """An MLLM of the paper: its LLM (HF Llama config values), vision tower and projector."""

    key: str
    mllm: str  # how the paper's Table I names it
    llm_name: str
    llm_config: tuple[tuple[str, Any], ...]  # LlamaConfig keyword arguments, as published
    llm_source: str
    vision: VisionTower
    projector: str  # LLaVA's `mm_projector_type`
    projector_source: str

    def hf_config(self) -> Any:
        from transformers import LlamaConfig

        return LlamaConfig(**dict(self.llm_config), use_cache=False)

    @property
    def shape(self) -> DecoderShape:
        return DecoderShape.from_hf_config(self.hf_config())

    @property
    def max_positions(self) -> int:
        return self.shape.max_positions

    def build_llm(self, device: str | torch.device = "meta", dtype: torch.dtype | None = None,
                  attn_implementation: str = "sdpa") -> nn.Module:
        """The causal LM, randomly initialised on `device` (meta: no weights, no memory)."""
        from transformers import LlamaForCausalLM

        config = self.hf_config()
        config._attn_implementation = attn_implementation
        previous = torch.get_default_dtype()
        try:
            if dtype is not None:
                torch.set_default_dtype(dtype)
            with torch.device(device):
                return LlamaForCausalLM(config).eval()
        finally:
            torch.set_default_dtype(previous)

    def projector_params(self) -> int:
        """mlp2x_gelu = Linear(mm_hidden, h) -> GELU -> Linear(h, h), with biases (LLaVA-1.5)."""
        if self.projector != "mlp2x_gelu":
            raise ValueError(f"unknown projector type {self.projector!r}")
        h, v = self.shape.hidden, self.vision.hidden
        return (v * h + h) + (h * h + h)

    def build_projector(self, device: str | torch.device = "meta") -> nn.Module:
        h, v = self.shape.hidden, self.vision.hidden
        with torch.device(device):
            return nn.Sequential(nn.Linear(v, h), nn.GELU(), nn.Linear(h, h))


_LLAMA2_7B = (
    ("hidden_size", 4096), ("intermediate_size", 11008), ("num_hidden_layers", 32),
    ("num_attention_heads", 32), ("num_key_value_heads", 32), ("vocab_size", 32000),
    ("max_position_embeddings", 4096), ("rms_norm_eps", 1e-5), ("rope_theta", 10000.0),
    ("hidden_act", "silu"), ("tie_word_embeddings", False),
)
_TINYLLAMA_1B = (
    ("hidden_size", 2048), ("intermediate_size", 5632), ("num_hidden_layers", 22),
    ("num_attention_heads", 32), ("num_key_value_heads", 4), ("vocab_size", 32000),
    ("max_position_embeddings", 2048), ("rms_norm_eps", 1e-5), ("rope_theta", 10000.0),
    ("hidden_act", "silu"), ("tie_word_embeddings", False),
)

BACKBONES: dict[str, PaperBackbone] = {
    "llava-1.5-7b": PaperBackbone(
        key="llava-1.5-7b",
        mllm="LLaVA (7B)",
        llm_name="Llama-2-7B (= Vicuna-7B-v1.5, the LLM of LLaVA-1.5-7B)",
        llm_config=_LLAMA2_7B,
        llm_source="config.json of meta-llama/Llama-2-7b-hf, lmsys/vicuna-7b-v1.5 and "
                   "liuhaotian/llava-v1.5-7b (identical LLM fields)",
        vision=VisionTower(
            name="CLIP ViT-L/14-336", family="clip", hidden=1024, intermediate=4096, layers=24, heads=16,
            image_size=336, patch_size=14,
            source="vision_config of openai/clip-vit-large-patch14-336 (LLaVA-1.5's mm_vision_tower)",
        ),
        projector="mlp2x_gelu",
        projector_source="liuhaotian/llava-v1.5-7b config.json: mm_projector_type mlp2x_gelu, "
                         "mm_hidden_size 1024",
    ),
    "tinyllava-1.5b": PaperBackbone(
        key="tinyllava-1.5b",
        mllm="TinyLLaVA (1.5B)",
        llm_name="TinyLlama-1.1B (the LLM of bczhou/TinyLLaVA-1.5B)",
        llm_config=_TINYLLAMA_1B,
        llm_source="config.json of TinyLlama/TinyLlama-1.1B-intermediate-step-1431k-3T "
                   "(= TinyLlama-1.1B-Chat-v1.0; the LLM of bczhou/TinyLLaVA-1.5B)",
        vision=VisionTower(
            name="SigLIP so400m-patch14-384", family="siglip", hidden=1152, intermediate=4304, layers=27,
            heads=16, image_size=384, patch_size=14,
            source="google/siglip-so400m-patch14-384 vision_config (bczhou/TinyLLaVA-1.5B-SigLIP, "
                   "mm_hidden_size 1152, 729 patches); HF SiglipVisionModel incl. its pooling head",
        ),
        projector="mlp2x_gelu",
        projector_source="bczhou/TinyLLaVA-1.5B: mm_projector_type mlp2x_gelu, mm_vision_select_layer -2",
    ),
}

# Other names a reader may use for the same backbones.
ALIASES: dict[str, str] = {
    "llava-7b": "llava-1.5-7b",
    "llama-2-7b": "llava-1.5-7b",
    "vicuna-7b": "llava-1.5-7b",
    "tinyllava": "tinyllava-1.5b",
    "tinyllama-1.1b": "tinyllava-1.5b",
}


def get_backbone(name: str) -> PaperBackbone:
    """The backbone `name` (a key of BACKBONES or an alias); unknown names raise ValueError."""
    key = ALIASES.get(name.strip().lower(), name.strip().lower())
    try:
        return BACKBONES[key]
    except KeyError:
        names = ", ".join(sorted(BACKBONES) + sorted(ALIASES))
        raise ValueError(f"unknown backbone {name!r} (available: {names})") from None


@functools.cache
def weight_free_llm(key: str) -> nn.Module:
    """The backbone's causal LM on the meta device, built once per process."""
    return get_backbone(key).build_llm("meta")


@functools.cache
def vision_params(key: str) -> int:
    """Parameters of the backbone's vision tower, counted on a weight-free (meta) build."""
    return sum(p.numel() for p in get_backbone(key).vision.build("meta").parameters())


@functools.cache
def llm_params(key: str) -> int:
    """Parameters of the backbone's causal LM (with lm head), counted on the weight-free build."""
    return sum(p.numel() for p in weight_free_llm(key).parameters())
