"""`random`: keep a uniformly random subset of the visual tokens (the random-pruning baseline).

Reference behaviour: UniPruneBench `methods/Random_PreLLM.py` (TianfanPeng/VLMUniPruneBench@f93768f,
lines 12-16) keeps `randperm(N)[:K]`; FastV (pkunlp-icler/FastV@d165972) uses a random mask when its
layer K is 0. Random selection is a strong baseline in recent benchmarks (UniPruneBench, arXiv 2511.02650).

    tokens [B, T*N, D] -> [B, budget, D]

Rule: per frame (default) each frame t keeps K_t tokens (`frame_budgets`: budget // T, the remainder to
the most recent frames); `allocation="global"` keeps `budget` tokens anywhere in the clip. The draw is
`keys = torch.rand(B, T*N, generator=ctx.generator)` and a group keeps its K largest keys: a uniformly
random K-subset, the same distribution as `sort(randperm(n)[:K])`, but drawn for the whole batch in one
call, so element b's tokens never depend on other elements' contents. The generator is required: the
same seed gives the same subset in every run, for every reducer compared on it.

Deviation from UniPruneBench's code: the kept indices are sorted (its code gathers in permutation order,
which scrambles the raster order; its README example sorts).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from ._ops import GroupResult, batched_gather, check_allocation, reduce_in_groups, sorted_topk_indices
from .api import Context, Reducer
from .registry import register


def random_group(tokens: Tensor, signals: dict[str, Tensor], k: int) -> GroupResult:
    """Keep the k tokens with the largest random keys signals["noise"] [G, n], in index order."""
    keep = sorted_topk_indices(signals["noise"], k)
    return GroupResult(batched_gather(tokens, keep), keep)


@register("random")
class RandomSelect(Reducer):
    signals: ClassVar[frozenset[str]] = frozenset({"generator"})
    stochastic: ClassVar[bool] = True
    learned: ClassVar[bool] = False

    def __init__(self, budget: int = 120, *, allocation: str = "frame", **geometry: Any) -> None:
        super().__init__(budget, **geometry)
        self.allocation = check_allocation(allocation)

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        generator = ctx.generator
        if not isinstance(generator, torch.Generator):
            raise ValueError(f"ctx.generator must be a torch.Generator, got {type(generator).__name__}")
        b, tn, _ = tokens.shape
        noise = torch.rand(b, tn, generator=generator, device=generator.device).to(tokens.device)
        out, ctx.source_index, _ = reduce_in_groups(
            tokens, {"noise": noise}, T=ctx.T, N=ctx.N, budget=self.budget,
            allocation=self.allocation, group_fn=random_group,
        )
        return out

    def macs(self, T: int, N: int, D: int) -> int:
        return 0  # no matmul-type work: a draw, a top-k and a gather

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, allocation={self.allocation!r}"
