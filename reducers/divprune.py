"""`divprune`: keep a maximally diverse subset of tokens (greedy max-min cosine distance).

Alvar et al., "DivPrune: Diversity-based Visual Token Pruning for Large Multimodal Models", CVPR 2025;
official code vbdi/divprune@799e2d950a, `LLaVA/llava/model/llava_arch.py` lines 146-171 (selection).

    tokens [B, T*N, D] -> [B, budget, D]      (no ctx signal: only the tokens themselves)

DivPrune casts pruning as a Max-Min Diversity Problem and solves it greedily on the cosine distance
Dist = 1 - cos(x_i, x_j) (fp32, [n, n] per group):
  1. first pick: the most isolated token, argmax_j of its distance to its nearest *other* token
     (the official code takes the second-smallest entry of each column; the smallest is the self-distance);
  2. pick i: argmax_j min_{s in picked} Dist[s, j], kept as a running minimum (O(K*n) instead of the
     official O(K^2*n) re-gather); picked tokens are masked so a token is never picked twice, even when
     the remaining ones are all duplicates (the official code can then re-pick index 0);
  3. keep = sorted picks: the selected tokens themselves, unchanged, in raster order.
The code works on the similarities (argmax of 1 - S == argmin of S), which skips one pass over [n, n].

Rule: per frame by default (K_t from `frame_budgets`); `allocation="global"` picks `budget` tokens over the
whole clip (an [T*N, T*N] distance matrix: 3000^2 * D MACs at the paper geometry).

Deviations: the official code runs on the projected tokens in the LLM's input space, batch element 0 only,
and finds the visual span by a hard-coded offset (35); this one runs on the tokens it is given (whatever
the harness passes, e.g. encoder output), on every batch element, with no offsets. The nearest-other
distance masks the diagonal instead of taking the second-smallest entry (the same value unless the
self-distance is not the column minimum, which only float noise on duplicates can cause).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from ._ops import GroupResult, batched_gather, check_allocation, l2_normalize, reduce_in_groups
from .api import Context, Reducer, frame_budgets
from .registry import register


def cosine_similarity_matrix(tokens: Tensor) -> Tensor:
    """[G, n, D] -> [G, n, n] pairwise cosine similarities, in fp32 (Dist = 1 - this)."""
    xn = l2_normalize(tokens)
    return xn @ xn.transpose(1, 2)


def divprune_select(tokens: Tensor, k: int) -> Tensor:
    """Greedy max-min picks [G, k] (in pick order) among tokens [G, n, D].

    Written on similarities S = 1 - Dist, which saves a pass over the [n, n] matrix: the farthest is the
    least similar, so argmax_j min_s Dist[s, j] == argmin_j max_s S[s, j] (ties to the lower index).
    """
    g, n, _ = tokens.shape
    sim = cosine_similarity_matrix(tokens)
    sim.diagonal(dim1=1, dim2=2).fill_(float("-inf"))  # a token is not its own nearest neighbour
    current = sim.amax(dim=-1).argmin(dim=-1)  # the most isolated token (S is symmetric)
    max_sim = torch.full((g, n), float("-inf"), device=tokens.device)
    picks = [current]
    for _ in range(k - 1):
        row = sim.gather(1, current[:, None, None].expand(g, 1, n))[:, 0]  # S[current, :]
        # +inf marks picked tokens: never the argmin, so never picked twice (even among duplicates).
        max_sim = torch.maximum(max_sim, row).scatter_(1, current[:, None], float("inf"))
        current = max_sim.argmin(dim=-1)
        picks.append(current)
    return torch.stack(picks, dim=1)


def divprune_group(tokens: Tensor, signals: dict[str, Tensor], k: int) -> GroupResult:
    keep = divprune_select(tokens, k).sort(dim=-1).values
    return GroupResult(batched_gather(tokens, keep), keep)


@register("divprune")
class DivPrune(Reducer):
    signals: ClassVar[frozenset[str]] = frozenset()
    stochastic: ClassVar[bool] = False
    learned: ClassVar[bool] = False

    def __init__(self, budget: int = 120, *, allocation: str = "frame", **geometry: Any) -> None:
        super().__init__(budget, **geometry)
        self.allocation = check_allocation(allocation)

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        out, ctx.source_index, _ = reduce_in_groups(
            tokens, {}, T=ctx.T, N=ctx.N, budget=self.budget,
            allocation=self.allocation, group_fn=divprune_group,
        )
        return out

    def macs(self, T: int, N: int, D: int) -> int:
        """The Gram matrix of each group, n * n * D (the running minimum is elementwise)."""
        if self.allocation == "global":
            return (T * N) ** 2 * D
        return sum(N * N * D for k in frame_budgets(self.budget, T) if k > 0)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, allocation={self.allocation!r}"
