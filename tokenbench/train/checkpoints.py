"""Checkpoints: safetensors files with a JSON header naming the config hash they were trained under.

Layout of a weights directory (one per profile; `tokenbench.train.weights_dir(profile)`):

    encoder.safetensors  (+ encoder.json)                 stage 1: the perception-pretrained encoder
    <llm_tag>/all-token.safetensors  (+ .json)            stage 2: LLM (proxy only) + projector + head
    <llm_tag>/all-token-bc.safetensors  (+ .json)         stage 2 before its DAgger round (training only)
    <llm_tag>/all-token-round<r>.safetensors  (+ .json)   DAgger round r < the last (recipe.dagger.rounds > 1)
    <llm_tag>/adapt/<reducer>@<budget>.safetensors (+ .json)  stage 3: projector + head + reducer params

`llm_tag` is `proxy` (profile.llm), `proxy-large` (profile.llm_large) or `hf-<name>-<hash>` (`--llm PATH`).
Each .json next to a checkpoint holds its open-loop waypoint errors on held-out episodes and timing.

Loading reads safetensors only (`safetensors.torch.load_file`): nothing is ever unpickled. A checkpoint
whose stored config hash differs from the current config's is refused with `CheckpointError`; a
finished checkpoint is never overwritten (writes go to a temp file, then an atomic rename, and a
stage that finds its checkpoint skips).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor

from tokenbench.atomic import atomic_path

FORMAT = "tokenbench-checkpoint-v1"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or was trained under a different config."""


def encoder_path(root: Path) -> Path:
    return Path(root) / "encoder.safetensors"


def replicate_suffix(replicate: int) -> str:
    """"" for the recipe's own training, "-replicate<S>" for training replicate S (beside it)."""
    return f"-replicate{int(replicate)}" if replicate else ""


def all_token_path(root: Path, llm_tag: str, replicate: int = 0) -> Path:
    return Path(root) / llm_tag / f"all-token{replicate_suffix(replicate)}.safetensors"


def behaviour_cloning_path(root: Path, llm_tag: str) -> Path:
    return Path(root) / llm_tag / "all-token-bc.safetensors"


def dagger_round_path(root: Path, llm_tag: str, round_: int) -> Path:
    """A DAgger round's model before the last round (the last one is all-token.safetensors)."""
    return Path(root) / llm_tag / f"all-token-round{round_}.safetensors"


def adapt_path(root: Path, llm_tag: str, reducer: str, budget: int, replicate: int = 0) -> Path:
    return Path(root) / llm_tag / "adapt" / f"{reducer}@{budget}{replicate_suffix(replicate)}.safetensors"


def report_path(checkpoint: Path) -> Path:
    return Path(checkpoint).with_suffix(".json")


def save_checkpoint(path: Path, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    """Write `tensors` + `meta` atomically; refuse to overwrite a finished checkpoint."""
    path = Path(path)
    if path.exists():
        raise CheckpointError(f"{path} exists already: a finished checkpoint is never overwritten")
    if "config_hash" not in meta:
        raise ValueError("checkpoint meta needs a config_hash")
    flat = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(flat, tmp, metadata={"format": FORMAT, "meta": json.dumps(meta, sort_keys=True)})


def read_meta(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found")
    try:
        with safe_open(str(path), framework="pt") as fh:
            header = fh.metadata() or {}
    except Exception as err:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({err})") from err
    if header.get("format") != FORMAT or "meta" not in header:
        raise CheckpointError(f"{path}: not a tokenbench checkpoint (no {FORMAT} header)")
    return json.loads(header["meta"])


def check_hash(path: Path, meta: dict[str, Any], expected_hash: str) -> None:
    found = meta.get("config_hash")
    if found != expected_hash:
        raise CheckpointError(
            f"{path} was trained under config hash {found}, but the current config hashes to {expected_hash} "
            f"(the profile, recipe, reducer, budget or LLM differ). Train into a fresh directory "
            f"(`tokenbench train --out DIR`) or remove the stale checkpoint; it is never overwritten."
        )


def load_checkpoint(path: Path, expected_hash: str) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """(tensors, meta) of a checkpoint trained under `expected_hash`; CheckpointError otherwise."""
    meta = read_meta(path)
    check_hash(path, meta, expected_hash)
    return load_file(str(path), device="cpu"), meta


def is_finished(path: Path, expected_hash: str) -> bool:
    """True if the checkpoint exists with the expected hash; False if absent; CheckpointError if stale."""
    if not Path(path).exists():
        return False
    check_hash(path, read_meta(path), expected_hash)
    return True


def prefixed(module: torch.nn.Module, prefix: str) -> dict[str, Tensor]:
    """A module's state dict (parameters and buffers) with `prefix.` keys."""
    return {f"{prefix}.{k}": v for k, v in module.state_dict().items()}


def load_prefixed(module: torch.nn.Module, tensors: dict[str, Tensor], prefix: str, path: Path) -> None:
    """Load the `prefix.` entries into `module` strictly; a missing or extra key is a CheckpointError."""
    sub = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    result = module.load_state_dict(sub, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(
            f"{path}: {prefix} weights do not fit the model (missing {result.missing_keys[:5]}, "
            f"unexpected {result.unexpected_keys[:5]})"
        )
