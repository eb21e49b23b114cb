"""Load trained weights into a DrivingMLLM, checking each checkpoint's config hash (safetensors only).

    load_mllm("default", reducer="storm", budget=120, weights=DIR)                # finetune protocol
    load_mllm("default", reducer="tome", weights=DIR, protocol="plug")  # all-token model + ToMe, no training

protocol "finetune": encoder + all-token LLM, then the reducer's stage-3 checkpoint (projector, head and
                  the reducer's parameters); for `all` the all-token model is the reducer's model.
protocol "plug":  encoder + the all-token model (LLM, projector, head) with a training-free reducer
                  plugged in, no adaptation. A learned reducer cannot be plugged (it has no weights).
replicate S > 0:  training replicate S's all-token model and stage-3 checkpoints instead of the recipe's
                  own (docs/model.md "Training replicates"); the encoder is shared.
"""

from __future__ import annotations

from pathlib import Path

from tokenbench.model.build import build_mllm
from tokenbench.model.mllm import DrivingMLLM
from tokenbench.profiles import PROTOCOLS, Profile

from .checkpoints import (
    CheckpointError,
    adapt_path,
    all_token_path,
    encoder_path,
    load_checkpoint,
    load_prefixed,
)
from .hashes import adapt_hash, all_token_hash, encoder_hash
from .recipe import Recipe


def _missing(path: Path, what: str, model: DrivingMLLM, root: Path, replicate: int = 0) -> CheckpointError:
    red = model.reducer
    rep = f" --replicate {replicate}" if replicate else ""
    return CheckpointError(
        f"no {what} checkpoint at {path}; train it with `tokenbench train --profile {model.profile.name} "
        f"--reducers {red.id} --budget {red.budget}{rep} --out {root}`"
    )


def load_mllm(
    profile: str | Profile,
    reducer: str = "all",
    budget: int | None = None,
    *,
    weights: Path | str,
    llm_path: Path | str | None = None,
    protocol: str = "finetune",
    llm_size: str = "base",
    seed: int = 0,
    replicate: int = 0,
) -> DrivingMLLM:
    """The trained DrivingMLLM: `build_mllm(profile, reducer, budget, llm_path, llm_size=, seed=)`
    with the checkpoints under `weights` loaded for `protocol` and `replicate` (module docstring)."""
    check_protocol(protocol)  # before building: a typo should not cost a model build
    model = build_mllm(profile, reducer, budget, llm_path, llm_size=llm_size, seed=seed)
    return load_weights(model, Path(weights), protocol=protocol, replicate=replicate).eval()


def check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r} (choose {', '.join(PROTOCOLS)})")


def load_weights(
    model: DrivingMLLM, root: Path, protocol: str = "finetune", replicate: int = 0
) -> DrivingMLLM:
    """Load the checkpoints under `root` into `model` in place (and return it); see the module docstring."""
    check_protocol(protocol)
    recipe = Recipe.for_profile(model.profile).for_replicate(replicate)
    root = Path(root)
    enc = encoder_path(root)
    if not enc.exists():
        raise _missing(enc, "encoder", model, root)
    tensors, _ = load_checkpoint(enc, encoder_hash(model.profile, recipe))
    load_prefixed(model.encoder, tensors, "encoder", enc)

    base = all_token_path(root, model.llm_tag, replicate)
    if not base.exists():
        raise _missing(base, "all-token model", model, root, replicate)
    tensors, _ = load_checkpoint(base, all_token_hash(model, recipe))
    if model.llm_choice.is_proxy:
        load_prefixed(model.llm, tensors, "llm", base)
    load_prefixed(model.projector, tensors, "projector", base)
    load_prefixed(model.head, tensors, "head", base)

    red = model.reducer
    if protocol == "plug":
        if red.learned:
            raise CheckpointError(
                f"reducer {red.id!r} is learned: it cannot be plugged in without training "
                f"(use protocol 'finetune')"
            )
        return model
    if not red.keeps_count:  # the identity reducer: its model is the all-token model
        return model
    path = adapt_path(root, model.llm_tag, red.id, red.budget, replicate)
    if not path.exists():
        raise _missing(path, f"adapted {red.id}@{red.budget}", model, root, replicate)
    tensors, _ = load_checkpoint(path, adapt_hash(model, recipe))
    load_prefixed(model.projector, tensors, "projector", path)
    load_prefixed(model.head, tensors, "head", path)
    load_prefixed(red, tensors, "reducer", path)
    return model
