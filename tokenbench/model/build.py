"""`build_mllm`: assemble a DrivingMLLM for a profile, a reducer and an LLM, randomly initialised.

    build_mllm("default", reducer="storm", budget=120)   # the architecture (cost counting, training's start)

The model knows nothing of training: trained weights are loaded by
`tokenbench.train.loading.load_mllm`, which builds through this function and then loads each
checkpoint (its format and config hashes belong to training).

LLM choice: `llm_path` (a local HF checkpoint, frozen) or `llm_size` "base" (profile.llm) / "large"
(profile.llm_large, the stand-in for the paper's larger scale). The reducer is built with the profile's
geometry: reducers.create(id, budget, dim=D, frames=T, tokens_per_frame=N, text_dim=LLM hidden).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

import reducers
from tokenbench.profiles import Profile, get_profile

from .encoder import DrivingEncoder, EncoderConfig
from .head import WaypointHead
from .llm import build_proxy_llm, freeze, llm_identity, load_hf_llm
from .mllm import DrivingMLLM
from .projector import Projector
from .text import ASSET, HFTextTokenizer, SentencePieceTokenizer, TextTokenizer

LLM_SIZES = ("base", "large")


def resolve_profile(profile: str | Profile) -> Profile:
    return profile if isinstance(profile, Profile) else get_profile(profile)


def encoder_config(profile: Profile) -> EncoderConfig:
    return EncoderConfig(dim=profile.dim, grid=tuple(profile.grid))


@dataclass(frozen=True)
class LLMChoice:
    """Which LLM a model uses: the proxy of a size, or a local HF checkpoint."""

    size: str = "base"
    path: Path | None = None

    def __post_init__(self) -> None:
        if self.size not in LLM_SIZES:
            raise ValueError(f"unknown LLM size {self.size!r} (choose {', '.join(LLM_SIZES)})")

    @staticmethod
    def parse(llm: str | Path | None = None, llm_size: str = "base") -> LLMChoice:
        """`llm` may be None, "base", "large" or a checkpoint path."""
        if llm is None or str(llm) in LLM_SIZES:
            return LLMChoice(size=str(llm) if llm is not None else llm_size)
        return LLMChoice(size=llm_size, path=Path(llm))

    @property
    def is_proxy(self) -> bool:
        return self.path is None


def tokenizer_for(choice: LLMChoice) -> TextTokenizer:
    if choice.path is not None and any(
        (choice.path / f).is_file() for f in ("tokenizer.json", "tokenizer.model")
    ):
        return HFTextTokenizer(choice.path)
    return SentencePieceTokenizer(ASSET)


def tokenizer_digest(tok: TextTokenizer) -> str:
    if isinstance(tok, SentencePieceTokenizer):
        return hashlib.sha256(Path(tok.path).read_bytes()).hexdigest()[:16]
    return f"hf-vocab-{tok.vocab_size}"


def build_llm(profile: Profile, choice: LLMChoice, seed: int = 0) -> nn.Module:
    if choice.path is not None:
        return load_hf_llm(choice.path)
    cfg = profile.llm if choice.size == "base" else profile.llm_large
    return build_proxy_llm(cfg, seed=seed)


def llm_tag(llm: nn.Module, choice: LLMChoice) -> str:
    """Directory name of the checkpoints trained on top of this LLM."""
    if choice.is_proxy:
        return "proxy" if choice.size == "base" else "proxy-large"
    ident = repr(sorted(llm_identity(llm).items())).encode()
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", choice.path.resolve().name)[:40] or "llm"
    return f"hf-{name}-{hashlib.sha256(ident).hexdigest()[:8]}"


def build_reducer(profile: Profile, reducer: str, budget: int, text_dim: int) -> reducers.Reducer:
    """The reducer at the profile's geometry; key_dim = the encoder's head-mean key width (D / heads)."""
    enc = encoder_config(profile)
    # every reducer takes key_dim (reducers.api.Reducer): one that does not fails here, loudly, rather
    # than counting its MACs at the wrong key width
    return reducers.create(reducer, budget, dim=profile.dim, frames=profile.frames,
                           tokens_per_frame=profile.tokens_per_frame, text_dim=text_dim,
                           key_dim=enc.dim // enc.heads)


def build_mllm(
    profile: str | Profile,
    reducer: str = "all",
    budget: int | None = None,
    llm_path: Path | str | None = None,
    *,
    llm_size: str = "base",
    seed: int = 0,
) -> DrivingMLLM:
    """A randomly initialised DrivingMLLM (eval mode; encoder and LLM frozen). See the module docstring."""
    prof = resolve_profile(profile)
    budget = prof.budget if budget is None else int(budget)
    choice = LLMChoice.parse(llm_path, llm_size)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        encoder = DrivingEncoder(encoder_config(prof))
        llm = build_llm(prof, choice, seed=seed)
        hidden = int(llm.config.hidden_size)
        red = build_reducer(prof, reducer, budget, hidden)
        projector = Projector(prof.dim, hidden)
        head = WaypointHead(hidden)
    model = DrivingMLLM(prof, encoder, red, projector, llm, head, tokenizer_for(choice))
    model.llm_choice = choice
    model.llm_tag = llm_tag(llm, choice)
    freeze(model.encoder)
    freeze(model.llm)
    return model.eval()
