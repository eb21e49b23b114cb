"""`tome`: Token Merging by bipartite soft matching, applied post hoc to the encoder's output tokens.

Bolya et al., "Token Merging: Your ViT But Faster", ICLR 2023; official code facebookresearch/ToMe@af95e4b1be,
`tome/merge.py`: `bipartite_soft_matching` (lines 18-107), `merge_wavg` (210-224), `merge_source` (227-238).

    tokens [B, T*N, D], ctx.keys [B, T*N, Dk] -> [B, budget, D]

One merging step on t tokens (as in merge.py, with no protected token since our encoder has no CLS):
split the tokens alternately into A (even positions) and B (odd), score every a in A by its best cosine
similarity to B (metric = keys, fp32), merge the r best-scoring A tokens into their best B partners, keep
the rest. r = min(t - K, t // 2): at most half the tokens go in one step (merge.py line 44), so reaching K
takes several steps (one frame 100 -> 4: 50, 25, 12, 6, 3). Features are size-weighted means
(`merge_wavg`): repeated over steps, that makes every output the plain mean of the original tokens it
contains (so sum(size * x) is kept). Sources are tracked (what `merge_source` does, kept as an index map:
original token -> output), and the means are computed once at the end from them, as one [K, n] @ [n, D]
product, instead of averaging the D-wide features at every step (same result, a fraction of the memory
traffic). Outputs are re-ordered by the smallest original index they contain (raster order for the LLM;
ToMe's own order is [unmerged A, B], facebookresearch/ToMe issue #45).

Rule: per frame by default (K_t from `frame_budgets`; frames never merge with each other);
`allocation="global"` merges over the whole clip (tokens of different frames may merge).

Fills ctx.source_index (the smallest original index in each merged token) and ctx.source_map
([B, budget, T*N], 1/size on each member: the output is source_map @ tokens).

Deviations from the official code, and why:
- Post hoc, after the encoder, instead of inside every encoder block: our encoder is frozen and shared by
  all reducers (the usual VLM port, docs reducers-spec §3.4), so there is no proportional attention
  (ToMe's `log size` bias).
- The metric of a merged token is the size-weighted mean of its members' keys (inside a ViT the next
  block recomputes keys from the merged features; post hoc there is no next block). Only its direction
  matters for the cosine, so the sum of the keys is tracked.
- The ranking sort is stable (ties keep index order) so that batched and single calls agree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from ._ops import (
    GroupedReducer,
    GroupResult,
    batched_gather,
    l2_normalize,
)
from .api import frame_budgets
from .registry import register


def merge_schedule(t: int, k: int) -> list[int]:
    """Tokens removed per step to go from t to k >= 1 tokens, at most half of them per step."""
    if k < 1:
        raise ValueError(f"ToMe merges down to k >= 1 tokens, got k={k}")
    schedule = []
    while t > k:
        r = min(t - k, t // 2)
        schedule.append(r)
        t -= r
    return schedule


@dataclass
class MergeState:
    """G groups of t (merged) tokens."""

    sums: Tensor  # [G, t, Dk + 1] fp32: sum of the member keys (the direction of their mean), then size
    group_of: Tensor  # [G, n0] long, the current token each original token belongs to (merge_source)

    @property
    def size(self) -> Tensor:  # [G, t] number of original tokens merged into each token
        return self.sums[..., -1]


def bipartite_merge_step(state: MergeState, r: int) -> MergeState:
    """One ToMe step: merge r of the t tokens (r <= t // 2) into their most similar partner."""
    t = state.sums.shape[1]
    if not 0 < r <= t // 2:
        raise ValueError(f"a bipartite step merges 1 .. t//2 = {t // 2} tokens, asked for r={r}")
    # Cosine of the mean keys: the size-weighted mean and the sum differ by a positive factor only.
    metric = l2_normalize(state.sums[..., :-1])
    scores = metric[:, ::2] @ metric[:, 1::2].transpose(1, 2)  # [G, |A|, |B|]
    best, partner = scores.max(dim=-1)  # best partner in B of every A token
    order = torch.sort(best, dim=-1, descending=True, stable=True).indices
    unmerged, merged = order[:, r:], order[:, :r]  # A tokens kept / merged into B
    target = partner.gather(1, merged)  # [G, r] B row each merged A token goes into

    # ToMe's `merge` with reduce="sum" on keys and sizes together (merge_wavg's numerator and
    # denominator): output [A unmerged, B with the merged A rows added in].
    a, b = state.sums[:, ::2], state.sums[:, 1::2].contiguous()
    g, nb, c = b.shape
    rows = (target + torch.arange(g, device=target.device)[:, None] * nb).reshape(-1)
    b.view(g * nb, c).index_add_(0, rows, batched_gather(a, merged).reshape(-1, c))  # rows, not elements
    sums = torch.cat([batched_gather(a, unmerged), b], dim=1)

    # Where every current token lands in that output; merged A tokens land on their B partner.
    # Composing these maps tracks the sources in O(n0) per step instead of a [t, n0] matrix.
    kept_a = unmerged.shape[1]
    new_position = torch.empty(state.sums.shape[:2], dtype=torch.long, device=order.device)
    landing = torch.cat([kept_a + target, torch.arange(kept_a, device=order.device).expand_as(unmerged)], 1)
    new_position[:, ::2] = torch.empty_like(order).scatter_(1, order, landing)  # order = [merged, unmerged]
    new_position[:, 1::2] = kept_a + torch.arange(t // 2, device=order.device)
    return MergeState(sums=sums, group_of=new_position.gather(1, state.group_of))


def smallest_member(state: MergeState) -> Tensor:
    """[G, t] long: the smallest original index merged into each token."""
    g, n0 = state.group_of.shape
    ar = torch.arange(n0, device=state.group_of.device).expand(g, n0)
    first = torch.full(state.sums.shape[:2], n0, dtype=torch.long, device=ar.device)
    return first.scatter_reduce(1, state.group_of, ar, reduce="amin")


def tome_merge(keys: Tensor, k: int) -> tuple[MergeState, Tensor]:
    """Match and merge n tokens (metric keys [G, n, Dk]) down to k, ordered by smallest member index.
    Returns the state and the smallest member index of each output [G, k] (ascending)."""
    g, n, _ = keys.shape
    ones = keys.new_ones(g, n, 1, dtype=torch.float32)
    state = MergeState(sums=torch.cat([keys.float(), ones], dim=-1),
                       group_of=torch.arange(n, device=keys.device).expand(g, n))
    for r in merge_schedule(n, k):
        state = bipartite_merge_step(state, r)
    first, order = smallest_member(state).sort(dim=-1)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(k, device=keys.device).expand(g, k))
    return MergeState(sums=batched_gather(state.sums, order), group_of=rank.gather(1, state.group_of)), first


def source_map(state: MergeState) -> Tensor:
    """[G, k, n0]: 1/size on each member of each merged token."""
    g, k = state.size.shape
    n0 = state.group_of.shape[1]
    membership = state.size.new_zeros(g, k, n0).scatter_(1, state.group_of[:, None, :], 1.0)
    return membership / state.size[..., None]


def tome_group(tokens: Tensor, signals: dict[str, Tensor], k: int) -> GroupResult:
    state, first = tome_merge(signals["keys"], k)
    weights = source_map(state)
    # The mean over each token's members: what repeated merge_wavg steps give, computed once at the end.
    return GroupResult(weights @ tokens.float(), first, weights)


@register("tome")
class ToMe(GroupedReducer):
    signals: ClassVar[frozenset[str]] = frozenset({"keys"})
    non_negative: ClassVar[frozenset[str]] = frozenset()
    group_fn = staticmethod(tome_group)

    def macs(self, T: int, N: int, D: int) -> int:
        """Per group: the A x B similarity of every step, ceil(t/2) * floor(t/2) * Dk (the merges are
        scatters), and the final member means as one [k, n] @ [n, D] product."""
        dk = self.key_dim or D
        groups = [(T * N, self.budget)] if self.allocation == "global" else [
            (N, k) for k in frame_budgets(self.budget, T)
        ]
        total = 0
        for t, k in groups:
            if k == 0:  # a frame with no budget (budget < T) is dropped, not merged
                continue
            total += k * t * D
            for r in merge_schedule(t, k):
                total += ((t + 1) // 2) * (t // 2) * dk
                t -= r
        return total

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, allocation={self.allocation!r}"
