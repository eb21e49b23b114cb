"""`all`: the identity reducer, the all-token reference row ("all-token LMDrive" in SToRM, Table I).

tokens [B, T*N, D] -> [B, T*N, D], unchanged. Costs nothing.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .api import Context, Reducer
from .registry import register


@register("all")
class AllTokens(Reducer):
    keeps_count = False

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        b, tn, _ = tokens.shape
        ctx.source_index = torch.arange(tn, device=tokens.device).expand(b, tn)
        return tokens
