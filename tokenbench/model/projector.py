"""Projector: visual tokens (width D) -> LLM hidden width H.

LLaVA-1.5's `mlp2x_gelu` (Linear, GELU, Linear), the projector TinyLLaVA also uses; SToRM §III-B
("we project the merged tokens") does not specify it further.

    tokens [B, K, D] -> [B, K, H]
"""

from __future__ import annotations

from torch import Tensor, nn


class Projector(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden))

    def forward(self, tokens: Tensor) -> Tensor:
        return self.net(tokens)
