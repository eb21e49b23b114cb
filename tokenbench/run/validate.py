"""Checks of a run's arguments, all done before the output directory is created (a refused run touches
nothing). Every problem is a `UsageError` naming the argument and the allowed values."""

from __future__ import annotations

from typing import Any

from ..errors import UsageError
from ..profiles import Profile


def resolve_reducers(spec: str, protocol: str = "finetune") -> tuple[str, ...]:
    """Reducer ids of a spec. Under --protocol plug (no training) "all" means every training-free
    reducer, and naming a learned one is an error."""
    import reducers

    try:
        ids = reducers.resolve(spec)
    except ValueError as err:
        raise UsageError(f"--reducers {spec!r}: {err}") from None
    if protocol == "plug":
        learned = [r for r in ids if reducers.get_class(r).learned]
        if spec.strip() in ("all", "*"):
            ids = [r for r in ids if r not in learned]
        elif learned:
            raise UsageError(f"--protocol plug runs training-free reducers only; {', '.join(learned)} "
                             "are learned (use --protocol finetune)")
    if not ids:
        raise UsageError(f"--reducers {spec!r} selects no reducer")
    return tuple(ids)


def check_budgets(budgets: tuple[int, ...], profile: Profile) -> None:
    total = profile.total_tokens
    for b in budgets:
        if b < 1:
            raise UsageError(f"budget {b} must be a positive number of tokens")
        if b > total:
            raise UsageError(
                f"budget {b} exceeds the {total} visual tokens of profile {profile.name!r} "
                f"(T={profile.frames} frames x N={profile.tokens_per_frame} tokens); use a budget <= {total}"
            )


def reducer_shapes(reducer_ids: tuple[str, ...], budgets: tuple[int, ...], profile: Profile
                   ) -> tuple[dict[str, bool], dict[tuple[str, int], int]]:
    """Build every reducer at every budget once (cheap) so a configuration a reducer rejects fails now.

    Returns (keeps_all: reducer -> True for the keep-every-token reference,
             visual_tokens: (reducer, budget) -> tokens the LLM receives).
    """
    import reducers

    keeps_all: dict[str, bool] = {}
    visual: dict[tuple[str, int], int] = {}
    T, N = profile.frames, profile.tokens_per_frame
    for rid in reducer_ids:
        keeps_all[rid] = not reducers.get_class(rid).keeps_count
        for b in (profile.total_tokens,) if keeps_all[rid] else budgets:
            try:
                r = reducers.create(rid, budget=b, dim=profile.dim, frames=T, tokens_per_frame=N,
                                    text_dim=profile.llm.hidden)
            except (ValueError, TypeError) as err:
                raise UsageError(
                    f"reducer {rid!r} cannot run at budget {b} with profile {profile.name!r}: {err}"
                ) from None
            visual[(rid, b)] = int(r.output_count(T, N))
    return keeps_all, visual


def check_device(device: str) -> None:
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UsageError(
                "--device cuda: torch sees no CUDA device here (torch.cuda.is_available() is False)")


def check_positive(name: str, value: Any, minimum: int = 1) -> None:
    if value is not None and value < minimum:
        raise UsageError(f"{name} must be >= {minimum}, got {value}")
