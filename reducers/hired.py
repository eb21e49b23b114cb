"""`hired`: HiRED-style early dropping: share the budget across partitions by importance, top-k in each.

Arif et al., "HiRED: Attention-Guided Token Dropping for Efficient Inference of High-Resolution
Vision-Language Models", AAAI 2025; official code hasanar1f/HiRED@502d6dd79a,
`transformers/src/transformers/models/llava_next/modeling_llava_next.py` lines 474-566 (budget and selection).

    tokens [B, T*N, D], ctx.attn_received [B, T*N] -> [B, budget, D]

HiRED splits a high-resolution image into partitions (sub-images), gives each a share of the token budget
from early-layer CLS attention, and keeps each partition's top tokens by late-layer CLS attention. Here the
partitions are the frames (optionally cut further into a grid of 2-D blocks, `blocks=(bh, bw)`):
  1. importance of partition p: the sum of attention received over its tokens (`importance="sum"`,
     default), or HiRED's own vote (`importance="vote"`): mark the top int((1 - alpha) * T*N) tokens by
     attention and count how many fall inside each partition (alpha = 0.5 as in all HiRED scripts);
  2. allocation: budget * importance / total, capped at the partition's size (excess re-shared among
     the others, water-filling), rounded by largest remainder, so the counts sum to the budget exactly
     (HiRED floors every share and can come up short, spec §8);
  3. selection: the top tokens by attention received within each partition (ties to the lower index),
     returned unchanged in frame-major, raster order.
With blocks, a partition is a 2-D block of the frame's Hg x Wg grid (block rows/columns split as evenly as
possible). The official region mapping reshapes the flat mask into horizontal bands of whole rows, which
is only right for a single column of sub-images; this uses the true 2-D blocks.

Deviations: no CLS token, so both signals are one map, the attention each token receives in the encoder's
last self-attention layer (not CLS attention at ViT layers 0 and 22); there is no full-image partition,
so HiRED's alpha share for the full image does not apply (alpha only sets the vote's marked fraction).
The allocation across frames is the method itself, so there is no `allocation` option.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from ._ops import check_signal_values, descending_rank
from .api import Context, Reducer
from .registry import register

IMPORTANCE = ("sum", "vote")


def block_partition(grid: tuple[int, int], blocks: tuple[int, int]) -> Tensor:
    """[Hg * Wg] long: the 2-D block (row-major id in 0 .. bh*bw-1) of every raster position of a grid."""
    (hg, wg), (bh, bw) = grid, blocks
    if not (1 <= bh <= hg and 1 <= bw <= wg):
        raise ValueError(f"blocks {blocks} must be between (1, 1) and the grid {grid}")
    block_row = torch.arange(hg) * bh // hg  # even split: rows floor(i * hg / bh) .. start a new block
    block_col = torch.arange(wg) * bw // wg
    return (block_row[:, None] * bw + block_col[None, :]).reshape(-1)


def region_counts(marked: Tensor, partition: Tensor, parts: int) -> Tensor:
    """marked [B, M] bool, partition [M] long -> [B, parts] number of marked tokens in each partition."""
    counts = marked.new_zeros(marked.shape[0], parts, dtype=torch.float64)
    return counts.index_add_(1, partition, marked.double())


def allocate_budget(weights: Tensor, total: int, caps: Tensor) -> Tensor:
    """Integer shares [B, P] of `total`, proportional to weights [B, P] >= 0, each <= caps [P], sum == total.

    Water-filling for the caps (a share above its cap is fixed at the cap and the excess re-shared), then
    largest-remainder rounding. Rows whose free partitions all weigh 0 share by capacity instead.
    """
    if total > int(caps.sum()):
        raise ValueError(f"cannot allocate {total} tokens to partitions holding {int(caps.sum())}")
    w = weights.double().clamp_min(0)
    cap = caps.to(w).expand_as(w)
    capped = torch.zeros_like(w, dtype=torch.bool)
    share = cap.clone()
    for _ in range(w.shape[1] + 1):  # each round caps at least one more partition, or stops
        free = total - torch.where(capped, cap, 0).sum(1, keepdim=True)
        wf = torch.where(capped, 0, w)
        wf = torch.where(wf.sum(1, keepdim=True) > 0, wf, torch.where(capped, 0, cap))
        share = torch.where(capped, cap, free * wf / wf.sum(1, keepdim=True).clamp_min(1e-300))
        over = (share > cap) & ~capped
        if not over.any():
            break
        capped |= over
    counts = share.floor().long().minimum(caps.expand_as(share))
    while True:  # largest remainder: +1 to the largest fractional parts that still have room
        missing = total - counts.sum(1, keepdim=True)
        if not (missing > 0).any():
            return counts
        room = counts < caps
        frac = torch.where(room, share - counts, float("-inf"))
        counts = counts + ((descending_rank(frac) < missing) & room).long()


@register("hired")
class HiRED(Reducer):
    signals: ClassVar[frozenset[str]] = frozenset({"attn_received"})
    stochastic: ClassVar[bool] = False
    learned: ClassVar[bool] = False

    def __init__(
        self,
        budget: int = 120,
        *,
        importance: str = "sum",
        alpha: float = 0.5,
        blocks: tuple[int, int] = (1, 1),
        **geometry: Any,
    ) -> None:
        super().__init__(budget, **geometry)
        if importance not in IMPORTANCE:
            raise ValueError(f"importance must be one of {IMPORTANCE}, got {importance!r}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}")
        if len(blocks) != 2 or min(blocks) < 1:
            raise ValueError(f"blocks must be two positive ints (rows, cols), got {blocks!r}")
        self.importance, self.alpha, self.blocks = importance, alpha, (int(blocks[0]), int(blocks[1]))

    def partitions(self, ctx: Context) -> tuple[Tensor, int]:
        """[T*N] partition id of every token (frame-major, blocks row-major in a frame), and #partitions."""
        assert ctx.grid is not None  # set by Context.__post_init__
        per_frame = self.blocks[0] * self.blocks[1]
        block = block_partition(ctx.grid, self.blocks)
        return (torch.arange(ctx.T)[:, None] * per_frame + block[None, :]).reshape(-1), ctx.T * per_frame

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        check_signal_values("attn_received", ctx.attn_received, non_negative=True)
        b, tn, _ = tokens.shape
        attn = ctx.attn_received.float()
        partition, parts = self.partitions(ctx)
        partition = partition.to(tokens.device)
        if self.importance == "sum":
            importance = attn.double().new_zeros(b, parts).index_add_(1, partition, attn.double())
        else:
            marked = descending_rank(attn) < max(1, int((1 - self.alpha) * tn))
            importance = region_counts(marked, partition, parts)
        caps = torch.bincount(partition, minlength=parts)
        counts = allocate_budget(importance, self.budget, caps)  # [B, parts]
        # Rank within the partition: sort by attention (stable), then stably by partition id.
        by_attention = torch.sort(attn, dim=-1, descending=True, stable=True).indices
        order = by_attention.gather(1, torch.sort(partition[by_attention], dim=-1, stable=True).indices)
        starts = torch.cumsum(caps, 0) - caps  # first sorted position of each partition
        rank_in_part = torch.arange(tn, device=tokens.device) - starts[partition[order]]
        keep_sorted = rank_in_part < counts.gather(1, partition[order])
        keep = torch.zeros(b, tn, dtype=torch.bool, device=tokens.device).scatter_(1, order, keep_sorted)
        index = keep.nonzero()[:, 1].reshape(b, self.budget)  # row-major: ascending, i.e. frame-major raster
        ctx.source_index = index
        return tokens.gather(1, index[..., None].expand(-1, -1, tokens.shape[2]))

    def macs(self, T: int, N: int, D: int) -> int:
        return 0  # sums, ranks and a gather: no matmul-type work

    def extra_repr(self) -> str:
        return (f"{super().extra_repr()}, importance={self.importance!r}, alpha={self.alpha}, "
                f"blocks={self.blocks}")
