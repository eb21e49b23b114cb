"""`prumerge`: LLaVA-PruMerge+ at a fixed budget: IQR outliers + uniform fill, k-NN merge, summary token.

Shang et al., "LLaVA-PruMerge: Adaptive Token Reduction for Efficient Large Multimodal Models",
arXiv 2403.15388 (ICCV 2025); official code 42Shawn/LLaVA-PruMerge@097c04116a,
`llava/model/multimodal_encoder/clip_encoder.py` (`token_prune_merge_advanced_plus`, lines 174-281).
Fixed-budget, no-CLS adaptation followed here: EffiVLM-Bench@ab3ee1837a
`kv_cache_compression/siglip_model.py` (`token_prune_merge_advanced_prumerge_plus`, lines 617-731).

    tokens [B, T*N, D], ctx.attn_received [B, T*N], ctx.keys [B, T*N, Dk] -> [B, budget, D]

A group (one frame = one "image") with budget K and n tokens, importance a = attention received:
  1. IQR outliers of a in this group: a > Q3 + 1.5 (Q3 - Q1) (upper fence only; at least the top token).
  2. Select K - 1 tokens: if K - 1 <= #outliers, the top K - 1 by a; otherwise all outliers, then the
     uniform-stride indices 0, s, 2s, ... (s = max(1, n // (K - 1))) not already selected, in that order,
     up to K - 1. (EB's random fill after that is unreachable: the outliers plus the stride indices
     always cover K - 1 distinct tokens, so no randomness is needed.)
  3. Merge: every selected token i becomes x_i + sum_{j in J_i} a_j x_j, J_i = its min(32, n - 1) nearest
     other tokens of the group (selected or not) by key cosine similarity (fp32); the weights a_j are
     *not* renormalised, as in the official code (the division is commented out), which inflates the
     norm of selected tokens when the neighbours' attention is large. Neighbours are taken from the
     original, unmerged tokens.
  4. Summary token: sum_{j not selected} a_j x_j, appended (the official "extra one token").
Exact count: (K - 1) selected + 1 summary = K. Order within a group: the selected tokens in index order,
then the summary token last. source_index of the summary = its largest-weight member.

Rule: per frame by default (K_t from `frame_budgets`; one summary token per frame, so K_t = 1 gives only
the summary); `allocation="global"` treats the whole clip as one image (one summary token, last).

Fills ctx.source_index and ctx.source_map (the merge weights: out == source_map @ tokens).

Deviations: no CLS token, so importance is the attention each token receives in the encoder's last
self-attention layer (mean over heads and queries, as EB's port), not a single-head full-width CLS
attention recomputed from hooked q/k; keys are the head-mean keys of that layer. IQR statistics are per
group (the official PruMerge code pools the whole batch; EB averages the ratio over images), so one
element's count never depends on another's. The budget is met as above (K - 1 + summary).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor

from ._ops import (
    GroupedReducer,
    GroupResult,
    batched_gather,
    descending_rank,
    l2_normalize,
    sorted_topk_indices,
)
from .api import frame_budgets
from .registry import register

NEIGHBOURS = 32  # k of the k-NN merge (clip_encoder.py line 156)


def iqr_outliers(attn: Tensor, rank: Tensor | None = None) -> Tensor:
    """[G, n] bool: a > Q3 + 1.5 IQR within each row (numpy's linear percentiles), or the row's top token.
    `rank` = descending_rank(attn) if already computed."""
    q1, q3 = torch.quantile(attn, torch.tensor([0.25, 0.75], device=attn.device), dim=-1, keepdim=True)
    rank = descending_rank(attn) if rank is None else rank
    return (attn > q3 + 1.5 * (q3 - q1)) | (rank == 0)


def select_tokens(attn: Tensor, count: int) -> Tensor:
    """The PruMerge+ fixed-budget selection of `count` tokens per row of attn [G, n], ascending indices.

    One priority key per token, integer classes so that no float can cross them: outliers (by attention)
    > uniform-stride indices (earlier first) > everything else (by attention, never reached).
    """
    n = attn.shape[-1]
    rank = descending_rank(attn)  # 0 = most attended
    position = torch.arange(n, device=attn.device).expand_as(rank)
    stride = max(1, n // count) if count else 1
    on_stride = position % stride == 0
    by_attention = n - rank  # 1 .. n
    key = torch.where(
        iqr_outliers(attn, rank), 4 * n + by_attention,
        torch.where(on_stride, 2 * n + n - position // stride, by_attention),
    )
    return sorted_topk_indices(key, count)


def prumerge_group(tokens: Tensor, signals: dict[str, Tensor], k: int) -> GroupResult:
    g, n, _ = tokens.shape
    attn, x = signals["attn_received"], tokens.float()
    kept = k - 1
    selected = select_tokens(attn, kept)  # [G, K - 1]
    weights = x.new_zeros(g, k, n)  # row i: contributions to output i
    if kept:
        keys = l2_normalize(signals["keys"])
        sim = batched_gather(keys, selected) @ keys.transpose(1, 2)  # [G, K-1, n] cosine similarities
        sim.scatter_(2, selected[..., None], float("-inf"))  # a token is not its own neighbour
        neighbours = sim.topk(min(NEIGHBOURS, n - 1), dim=-1).indices  # [G, K-1, m]
        neighbour_attn = attn[:, None, :].expand(-1, kept, -1).gather(2, neighbours)
        weights[:, :kept].scatter_(2, neighbours, neighbour_attn).scatter_(2, selected[..., None], 1.0)
    pruned = torch.ones(g, n, dtype=torch.bool, device=x.device).scatter_(1, selected, False)
    summary = torch.where(pruned, attn, torch.zeros_like(attn))
    weights[:, kept] = summary
    # The summary's representative: its heaviest member (pruned tokens only; ties to the lower index).
    representative = torch.where(pruned, attn, torch.full_like(attn, -1.0)).argmax(dim=-1, keepdim=True)
    return GroupResult(weights @ x, torch.cat([selected, representative], dim=1), weights)


@register("prumerge")
class PruMerge(GroupedReducer):
    signals: ClassVar[frozenset[str]] = frozenset({"attn_received", "keys"})
    non_negative: ClassVar[frozenset[str]] = frozenset({"attn_received"})
    group_fn = staticmethod(prumerge_group)

    def macs(self, T: int, N: int, D: int) -> int:
        """Per group: key similarity (K-1) * n * Dk, and the merge as one [K, n] @ [n, D] product."""
        dk = self.key_dim or D
        groups = [(T * N, self.budget)] if self.allocation == "global" else [
            (N, k) for k in frame_budgets(self.budget, T) if k > 0
        ]
        return sum((k - 1) * n * dk + k * n * D for n, k in groups)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, allocation={self.allocation!r}"
