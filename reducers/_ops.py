"""Small tensor helpers shared by the training-free reducers (no method logic lives here).

Shapes: B batch, T frames, N tokens per frame, D token width, Dk key width. A *group* is the unit a
method reduces on its own: one frame (per-frame allocation, G = B * frames in the group, n = N) or the
whole clip (global allocation, G = B, n = T*N). Methods write one pure function over a batch of groups,

    group_fn(tokens [G, n, D], signals {name: [G, n, ...]}, k) -> GroupResult(tokens [G, k, D], ...)

and `reduce_in_groups` cuts the clip into groups, runs it, and puts the outputs back together in
frame-major order with global source indices. Frames that share a budget are reduced in one batched call:
`frame_budgets` gives at most two distinct counts, in two contiguous runs of frames, so a per-frame
method costs at most two calls whatever T is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .api import Context, Reducer, frame_budgets

ALLOCATIONS = ("frame", "global")
# Added to norms before dividing: a zero key or token must give similarity 0, not NaN.
NORM_EPS = 1e-6


def check_allocation(allocation: str) -> str:
    """Validate an `allocation` hyper-parameter ("frame": budget per frame, "global": over all frames)."""
    if allocation not in ALLOCATIONS:
        raise ValueError(f"allocation must be one of {ALLOCATIONS}, got {allocation!r}")
    return allocation


def check_signal_values(name: str, value: Tensor, *, non_negative: bool = False) -> None:
    """Raise ValueError if a ctx signal holds NaN/inf (or negative values where scores must be >= 0)."""
    # abs().amax() propagates NaN and inf: an exact test, several times cheaper than isfinite().all().
    if not torch.isfinite(value.abs().amax()):
        raise ValueError(f"ctx.{name} contains NaN or inf")
    if non_negative and value.amin() < 0:
        raise ValueError(f"ctx.{name} must be non-negative (attention weights), got minimum {value.min()}")


def l2_normalize(x: Tensor) -> Tensor:
    """Row-wise L2 normalisation in fp32 (similarities in bf16 are too noisy to rank)."""
    x = x.float()
    return x / (x.norm(dim=-1, keepdim=True) + NORM_EPS)


def cosine_similarity(a: Tensor, b: Tensor) -> Tensor:
    """[G, p, C] x [G, q, C] -> [G, p, q] cosine similarities, in fp32."""
    return l2_normalize(a) @ l2_normalize(b).transpose(1, 2)


def batched_gather(x: Tensor, index: Tensor) -> Tensor:
    """x [G, n, *rest], index [G, k] long -> x[g, index[g]] as [G, k, *rest]."""
    if x.dim() == 2:
        return x.gather(1, index)
    # Whole rows through index_select on the flattened groups: far cheaper on CPU than `gather` with an
    # index expanded over the feature axis, which is resolved element by element.
    g, n = x.shape[:2]
    offsets = torch.arange(g, device=x.device)[:, None] * n
    rows = x.reshape(g * n, *x.shape[2:]).index_select(0, (index + offsets).reshape(-1))
    return rows.reshape(*index.shape, *x.shape[2:])


def sorted_topk_indices(scores: Tensor, k: int) -> Tensor:
    """Indices of the k largest entries of each row of scores [G, n], in ascending index order.
    Ties go to the lower index (a stable sort; `topk` leaves tie order unspecified)."""
    top = torch.sort(scores, dim=-1, descending=True, stable=True).indices[:, :k]
    return top.sort(dim=-1).values


def descending_rank(scores: Tensor) -> Tensor:
    """Rank of each entry in its row, 0 = largest; ties go to the lower index (stable sort). [G, n] long."""
    order = torch.sort(scores, dim=-1, descending=True, stable=True).indices
    positions = torch.arange(scores.shape[-1], device=scores.device).expand_as(order)
    return torch.empty_like(order).scatter_(-1, order, positions)


def complement_indices(index: Tensor, n: int) -> Tensor:
    """The n - k indices of range(n) not in index [G, k] (distinct entries), ascending: [G, n - k]."""
    taken = torch.zeros(index.shape[0], n, dtype=torch.bool, device=index.device)
    taken.scatter_(1, index, True)
    # Taken positions sort after every free one; the stable sort keeps free ones in index order.
    key = taken.long() * n + torch.arange(n, device=index.device)
    return key.sort(dim=-1).indices[:, : n - index.shape[1]]


@dataclass
class GroupResult:
    """What a method returns for a batch of G groups of n tokens each, reduced to k tokens."""

    tokens: Tensor  # [G, k, D]
    source_index: Tensor  # [G, k] long: index (0..n-1, within the group) of each output's representative
    source_map: Tensor | None = None  # [G, k, n] weight of each input in each output (merging methods)


GroupFn = Callable[[Tensor, dict[str, Tensor], int], GroupResult]


@dataclass(frozen=True)
class FrameRun:
    """Frames first .. stop-1, all with the same budget k."""

    first: int
    stop: int
    k: int


def frame_runs(budgets: list[int]) -> list[FrameRun]:
    """Contiguous runs of frames with equal budgets, skipping frames whose budget is 0."""
    runs: list[FrameRun] = []
    for t, k in enumerate(budgets):
        if runs and runs[-1].k == k and runs[-1].stop == t:
            runs[-1] = FrameRun(runs[-1].first, t + 1, k)
        else:
            runs.append(FrameRun(t, t + 1, k))
    return [run for run in runs if run.k > 0]


def frames_as_groups(x: Tensor, T: int, N: int, run: FrameRun) -> Tensor:
    """[B, T*N, *rest] -> the frames of `run` as groups [B * frames, N, *rest]."""
    b, rest = x.shape[0], x.shape[2:]
    return x.reshape(b, T, N, *rest)[:, run.first : run.stop].reshape(b * (run.stop - run.first), N, *rest)


def reduce_in_groups(
    tokens: Tensor,
    signals: dict[str, Tensor],
    *,
    T: int,
    N: int,
    budget: int,
    allocation: str,
    group_fn: GroupFn,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Run `group_fn` per frame (K_t from `frame_budgets`) or once over the clip, and reassemble.

    tokens [B, T*N, D]; every signal is per token, [B, T*N, ...]. Returns (tokens [B, budget, D],
    source_index [B, budget] long with global indices, source_map [B, budget, T*N] or None). Outputs are
    frame-major; the order within a group is the group function's.
    """
    if allocation == "global":
        result = group_fn(tokens, signals, budget)
        return result.tokens, result.source_index, result.source_map

    b, tn = tokens.shape[0], tokens.shape[1]
    outs, sources, maps = [], [], []
    for run in frame_runs(frame_budgets(budget, T)):
        frames = run.stop - run.first
        result = group_fn(
            frames_as_groups(tokens, T, N, run),
            {name: frames_as_groups(value, T, N, run) for name, value in signals.items()},
            run.k,
        )
        outs.append(result.tokens.reshape(b, frames * run.k, -1))
        offsets = (run.first + torch.arange(frames, device=tokens.device)) * N  # first row of each frame
        local = result.source_index.reshape(b, frames, run.k)
        sources.append((local + offsets[None, :, None]).reshape(b, -1))
        maps.append(result.source_map)
    source_map = None
    if all(m is not None for m in maps):
        # Block-diagonal: the rows of frame t draw only on the columns of frame t. The blocks are the
        # diagonal (frame of the row == frame of the column) of a [B, frames, k, T, N] view of the rows.
        source_map = outs[0].new_zeros(b, budget, tn, dtype=torch.float32)
        row = 0
        for run, block in zip(frame_runs(frame_budgets(budget, T)), maps):
            frames = run.stop - run.first
            rows = source_map[:, row : row + frames * run.k].view(b, frames, run.k, T, N)
            rows.diagonal(offset=run.first, dim1=1, dim2=3).copy_(
                block.reshape(b, frames, run.k, N).permute(0, 2, 3, 1)
            )
            row += frames * run.k
    return _cat(outs), _cat(sources), source_map


def _cat(parts: list[Tensor]) -> Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


class GroupedReducer(Reducer):
    """Base of the training-free reducers that run one pure `group_fn` per frame (or once over the whole
    clip with allocation="global") through `reduce_in_groups`; a subclass sets `group_fn` (a staticmethod),
    the `signals` it reads and which of them must be non-negative."""

    group_fn: Callable[..., GroupResult]
    non_negative: frozenset[str] = frozenset()

    def __init__(self, budget: int = 120, *, allocation: str = "frame", **geometry: object) -> None:
        super().__init__(budget, **geometry)
        self.allocation = check_allocation(allocation)

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        inputs: dict[str, Tensor] = {}
        for name in sorted(self.signals):
            value = getattr(ctx, name)
            check_signal_values(name, value, non_negative=name in self.non_negative)
            inputs[name] = value.float() if name == "attn_received" else value
        out, ctx.source_index, ctx.source_map = reduce_in_groups(
            tokens, inputs, T=ctx.T, N=ctx.N, budget=self.budget, allocation=self.allocation,
            group_fn=type(self).group_fn,
        )
        return out.to(tokens.dtype)
