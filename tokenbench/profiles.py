"""Run profiles: the model geometry and sizes that `smoke`, `default` and `paper` fix.

`paper` is the SToRM paper's geometry (T=30, N=100, D=256, budget 120; for a GPU). `default` keeps
N=100 and budget 120 and shrinks T, D and the LLM so that training and closed-loop evaluation fit this
2-core CPU machine (see README "Profiles"). `smoke` is for CI: seconds.

Field names are a contract used by the model, cost and run code; values may be tuned by the model
owner (retraining the shipped weights, whose config hash then changes).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class LLMConfig:
    """A decoder-only LLM in Hugging Face terms (Llama architecture unless `arch` says otherwise)."""

    arch: str = "llama"  # "llama" or "qwen2"
    hidden: int = 128
    layers: int = 4
    heads: int = 4
    kv_heads: int = 2
    intermediate: int = 344
    vocab: int = 512  # must cover the SentencePiece vocabulary
    max_positions: int = 4096


@dataclass(frozen=True)
class Profile:
    name: str
    frames: int  # T: frames the model sees
    frame_stride: int  # policy steps between two frames in the history buffer
    tokens_per_frame: int  # N
    grid: tuple[int, int]  # (Hg, Wg), Hg * Wg == N
    dim: int  # D: visual token width
    budget: int  # visual tokens after reduction
    text_tokens: int  # max instruction tokens fed to the LLM (padded / truncated)
    llm: LLMConfig
    llm_large: LLMConfig  # the second, larger proxy LLM (stand-in for the paper's larger scale)
    train: dict[str, Any] = field(default_factory=dict)  # training recipe knobs (owned by tokenbench.train)

    @property
    def total_tokens(self) -> int:
        return self.frames * self.tokens_per_frame

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def config_hash(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


# Recipe overrides per profile (tokenbench.train.recipe.Recipe; `paper` uses its defaults).
# How a reducer meets the model: "finetune" trains it with the model (stage 3, the fair protocol);
# "plug" plugs a training-free reducer into the all-token model with no adaptation. Shared by
# `tokenbench train`, `drive` and `run` (one definition, so their choices cannot drift apart).
PROTOCOLS: tuple[str, ...] = ("finetune", "plug")

_SMOKE_TRAIN: dict[str, Any] = {
    "data": {"tracks": ["tiny"], "episodes": 3, "heldout_every": 3, "sample_stride": 2},
    "encoder": {"steps": 4, "batch": 8, "warmup": 1},
    "all_token": {"steps": 4, "batch": 4, "warmup": 1},
    "dagger": {"episodes": 1, "optim": {"steps": 3, "batch": 4, "warmup": 1}},
    "adapt": {"steps": 3, "batch": 4, "warmup": 1},
    "adapt_samples": 32,
    "eval_samples": 16,
}

# Two DAgger rounds (the recipe's default is one): in a pilot the second round drove `long` 9.5 DS and
# `short` 4.5 DS better and `tiny` 6.6 DS worse than one round, on the same machine and seeds
# (reports/pilot-dagger-round2, docs/model.md "Recipe history"); chosen on the three-track mean of the
# all-token model, the same recipe for every reducer. `paper` keeps one round (nothing measured there).
_DEFAULT_TRAIN: dict[str, Any] = {"dagger": {"rounds": 2}}

PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        name="smoke", frames=2, frame_stride=1, tokens_per_frame=100, grid=(10, 10), dim=32,
        budget=20, text_tokens=32,
        llm=LLMConfig(hidden=32, layers=1, heads=2, kv_heads=1, intermediate=64),
        llm_large=LLMConfig(hidden=48, layers=2, heads=2, kv_heads=1, intermediate=96),
        train=_SMOKE_TRAIN,
    ),
    "default": Profile(
        name="default", frames=6, frame_stride=2, tokens_per_frame=100, grid=(10, 10), dim=64,
        budget=120, text_tokens=48,
        llm=LLMConfig(hidden=128, layers=4, heads=4, kv_heads=2, intermediate=344),
        llm_large=LLMConfig(hidden=256, layers=6, heads=8, kv_heads=4, intermediate=688),
        train=_DEFAULT_TRAIN,
    ),
    "paper": Profile(
        name="paper", frames=30, frame_stride=1, tokens_per_frame=100, grid=(10, 10), dim=256,
        budget=120, text_tokens=40,
        llm=LLMConfig(hidden=512, layers=8, heads=8, kv_heads=4, intermediate=1376),
        llm_large=LLMConfig(hidden=1024, layers=12, heads=16, kv_heads=8, intermediate=2752),
    ),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r} (choose from {', '.join(PROFILES)})") from None
