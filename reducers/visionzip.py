"""`visionzip`: dominant tokens by attention + contextual tokens merged around uniform targets.

Yang et al., "VisionZip: Longer is Better but Not Necessary in Vision Language Models", CVPR 2025;
official code dvlab-research/VisionZip@3151f6df4f, `visionzip/clip_encoder.py` lines 38-84; no-CLS port:
EffiVLM-Bench@ab3ee1837a `kv_cache_compression/siglip_model.py` lines 143-191.

    tokens [B, T*N, D], ctx.attn_received [B, T*N], ctx.keys [B, T*N, Dk] -> [B, budget, D]

A group with budget K and n tokens is split K = dominant + contextual, dominant = round_half_up(K*54/64)
(the README default 54 + 10 = 64 scaled; the parts always sum to K: 4 -> 3 + 1, 120 -> 101 + 19):
  1. dominant: the `dominant` tokens with the most attention received (kept as they are);
  2. contextual: of the R = n - dominant remaining tokens (ascending index), the targets are the ones at
     positions 0, s, 2s, ... (s = max(1, R // contextual)), the first `contextual` of them; every other
     remaining token is assigned to the target with the highest key cosine similarity (fp32), and each
     contextual token is target + mean(assigned tokens) (target *plus* the mean, as in the official code;
     a target with no members stays itself).
Outputs are ordered by representative index (the dominant token itself, or the target).

Rule: per frame by default (K_t from `frame_budgets`, split per frame); `allocation="global"` runs once over
all T*N tokens (at the paper's 120: 101 dominant + 19 contextual).

Fills ctx.source_index (the dominant token, or the target) and ctx.source_map (1 on a dominant token;
1 on the target and 1/count on each member for a contextual token: out == source_map @ tokens).

Deviations: our encoder has no CLS token, so (as in the EffiVLM-Bench no-CLS port) dominance is the
attention each token receives in the encoder's last self-attention layer (mean over heads and queries),
not CLS attention summed over heads at layer -2, and there is no CLS slot among the dominant tokens;
keys come from that same last layer. The split uses round-half-up of K*54/64 instead of EB's two floors
(which can lose a token). Targets are uniform in flat index order, as in the official code.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import Tensor

from ._ops import (
    GroupedReducer,
    GroupResult,
    batched_gather,
    complement_indices,
    cosine_similarity,
    sorted_topk_indices,
)
from .api import frame_budgets
from .registry import register

DOMINANT_SHARE = 54 / 64  # README default: 54 dominant + 10 contextual


def split_budget(k: int) -> tuple[int, int]:
    """(dominant, contextual) for a budget k: round_half_up(k * 54/64) and the rest."""
    dominant = min(k, math.floor(k * DOMINANT_SHARE + 0.5))
    return dominant, k - dominant


def contextual_layout(n: int, k: int) -> tuple[int, int, int]:
    """(dominant, contextual, step) for a group of n tokens reduced to k."""
    dominant, contextual = split_budget(k)
    step = max(1, (n - dominant) // contextual) if contextual else 0
    return dominant, contextual, step


def visionzip_group(tokens: Tensor, signals: dict[str, Tensor], k: int) -> GroupResult:
    g, n, _ = tokens.shape
    dominant, contextual, step = contextual_layout(n, k)
    x = tokens.float()
    dom = sorted_topk_indices(signals["attn_received"], dominant)  # [G, dominant], ties to lower index
    out, rep = [batched_gather(x, dom)], [dom]
    rows = [torch.zeros(g, dominant, n, device=x.device).scatter_(2, dom[..., None], 1.0)]
    if contextual:
        rest = complement_indices(dom, n)  # [G, R] ascending
        is_target = torch.zeros(rest.shape[1], dtype=torch.bool, device=x.device)
        is_target[torch.arange(contextual, device=x.device) * step] = True
        targets, members = rest[:, is_target], rest[:, ~is_target]  # [G, c], [G, R - c]
        keys = signals["keys"]
        sim = cosine_similarity(batched_gather(keys, members), batched_gather(keys, targets))  # [G, R-c, c]
        assign = sim.argmax(dim=-1)  # [G, R - c]
        counts = x.new_zeros(g, contextual).scatter_add_(1, assign, x.new_ones(assign.shape)).clamp_min(1)
        weights = x.new_zeros(g, contextual, n).scatter_(2, targets[..., None], 1.0)
        # member m adds 1/count to row assign[m], column members[m] (flat index row * n + column)
        weights.view(g, contextual * n).scatter_(1, assign * n + members, (1.0 / counts).gather(1, assign))
        out.append(weights @ x)  # target + mean of its members (the official code's one-hot bmm)
        rep.append(targets)
        rows.append(weights)
    out_all, rep_all, map_all = torch.cat(out, 1), torch.cat(rep, 1), torch.cat(rows, 1)
    order = rep_all.argsort(dim=-1)
    return GroupResult(
        batched_gather(out_all, order), rep_all.gather(1, order), batched_gather(map_all, order)
    )


@register("visionzip")
class VisionZip(GroupedReducer):
    signals: ClassVar[frozenset[str]] = frozenset({"attn_received", "keys"})
    non_negative: ClassVar[frozenset[str]] = frozenset({"attn_received"})
    group_fn = staticmethod(visionzip_group)

    def macs(self, T: int, N: int, D: int) -> int:
        """Per group: member-to-target key similarity (R - c) * c * Dk, and the contextual tokens as one
        [c, n] @ [n, D] product (target + mean of members; the official code's one-hot bmm)."""
        dk = self.key_dim or D
        groups = [(T * N, self.budget)] if self.allocation == "global" else [
            (N, k) for k in frame_budgets(self.budget, T) if k > 0
        ]
        total = 0
        for n, k in groups:
            dominant, contextual, _ = contextual_layout(n, k)
            total += (n - dominant - contextual) * contextual * dk + contextual * n * D
        return total

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, allocation={self.allocation!r}"
