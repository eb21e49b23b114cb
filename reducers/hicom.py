"""HiCom: hybrid-level instruction injection for video token compression (Liu et al., CVPR 2025;
code lntzm/HICom, `hicom/model/projector.py`), re-sized for a CLS-free driving encoder.

    tokens       [B, T*N, D]  frame-major, each frame an Hg x Wg grid   -> grid [T, Hg, Wg, D]
    instruction  c = text2qk(masked mean of ctx.text_embeds)  [B, D]   (MLP, Dt -> D -> D)
    local        one query per kt x ks x ks window of the (T, Hg, Wg) grid (HiCom's balanced overlap when a
                 side is not divisible): "direct" injection, the query IS c; single-head attention
                 softmax(c . x / sqrt(D)) over the window's tokens, output = weighted sum of the tokens,
                 then a readout MLP                                    -> [B, n_local, D]
    global       G learned queries, "coarse" (FiLM) injection LN(q * (1 + gamma(c)) + beta(c)); multi-head
                 attention (heads of 128 channels, q/k/v/out linears) over all T*N tokens with a fixed 3-D
                 sin-cos position code added to the keys/values; readout MLP(q + attention)  -> [B, G, D]
    output       concat[local, global]  [B, budget, D]; local tokens in (t, h, w) window order (frame-major),
                 global tokens last

Counts: n_local = ceil(T/kt) * ceil(Hg/ks) * ceil(Wg/ks) and G = budget - n_local (`plan_counts`): the
largest local grid not exceeding `local_share` (default 0.75) of the budget, over all kt in 1..T and square
spatial kernels ks in 1..max(Hg, Wg); ties go to the smaller window (less overlap), then the smaller kt;
the rest of the budget are global queries. Example, the paper geometry T=30, 10 x 10, budget 120: cap 90,
kt=3, ks=4 -> 10 x 3 x 3 = 90 local windows of 3 x 4 x 4 tokens (a 10-long side splits as [0,4) [3,7) [6,10))
+ G = 30 global (HiCom's release: kt=4, ks=3, G=32 on 32 x 27 x 27 SigLIP tokens). A budget of 1 gives one
local window over everything and no global branch.

Deviations from HiCom (stated): the instruction vector is the mean of the LLM's token embeddings through a
learned MLP (HiCom: the SigLIP text tower's pooled output; our encoder has no text-aligned space, so
text2qk must learn the alignment); keys and values of the local attention are the tokens themselves (HiCom:
keys from SigLIP's head MLP, values from layer -2); the global queries start from N(0, 0.02) instead of
zeros, because zero queries under FiLM are all equal to LN(beta(c)) and, receiving identical gradients,
stay equal (G identical tokens); following the paper rather than the release code (reducers-spec §9.6), the
local level uses direct and the global level coarse injection. The global attention is computed in the
re-associated form (qformer.reassociated_cross_attention), equal to the standard one. Every output is a
learned query: `ctx.source_index` is -1; `ctx.source_map` holds the attention weights (head mean for global).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from .api import Context, Reducer
from .qformer import (
    check_text_signals,
    merge_heads,
    reassociated_cross_attention,
    reassociated_cross_attention_macs,
    split_heads,
)
from .registry import register
from .storm_predictor import attention_heads


# ---------------------------------------------------------------------------------------------- counts
def balanced_groups(length: int, kernel: int) -> list[range]:
    """ceil(length / kernel) groups of exactly `kernel` consecutive indices covering 0..length-1.

    HiCom's `balance_divide_feature`: when kernel does not divide length, later groups start early and
    overlap their predecessor; the overlap is spread as evenly as possible over the gaps, the later gaps
    taking the extra (HiCom's code handles only overlaps of <= 1 per gap; this generalises it).
    """
    if length < 1 or kernel < 1:
        raise ValueError(f"balanced_groups needs length, kernel >= 1, got {length}, {kernel}")
    kernel = min(kernel, length)
    groups = math.ceil(length / kernel)
    if groups == 1:
        return [range(length)]
    overlap = groups * kernel - length
    base, extra = divmod(overlap, groups - 1)
    starts, start = [0], 0
    for gap in range(groups - 1):
        start += kernel - base - (1 if gap >= groups - 1 - extra else 0)
        starts.append(start)
    return [range(s, s + kernel) for s in starts]


def local_window_index(T: int, grid: tuple[int, int], kt: int, ks: int) -> Tensor:
    """[n_windows, window_size] flat token indices (t*N + h*Wg + w) of each kt x ks x ks window, windows in
    (t, h, w) row-major order, tokens inside a window in (t, h, w) order."""
    hg, wg = grid
    t_groups, h_groups, w_groups = balanced_groups(T, kt), balanced_groups(hg, ks), balanced_groups(wg, ks)
    n = hg * wg
    rows = [
        [t * n + h * wg + w for t in tg for h in hg_ for w in wg_]
        for tg in t_groups for hg_ in h_groups for wg_ in w_groups
    ]
    return torch.tensor(rows, dtype=torch.long)


def local_count(T: int, grid: tuple[int, int], kt: int, ks: int) -> int:
    hg, wg = grid
    return math.ceil(T / min(kt, T)) * math.ceil(hg / min(ks, hg)) * math.ceil(wg / min(ks, wg))


@dataclass(frozen=True)
class HiComPlan:
    kt: int
    ks: int
    n_local: int
    n_global: int


def plan_counts(T: int, grid: tuple[int, int], budget: int, local_share: float = 0.75) -> HiComPlan:
    """Pick (kt, ks) and G so that n_local + G == budget exactly (rule in the module docstring)."""
    if budget < 1:
        raise ValueError(f"budget must be >= 1, got {budget}")
    if not 0 < local_share <= 1:
        raise ValueError(f"local_share must be in (0, 1], got {local_share}")
    cap = max(1, int(local_share * budget))
    best: tuple[int, int, int, int] | None = None  # (-count, window volume, kt, ks): smallest wins
    for kt in range(1, T + 1):
        for ks in range(1, max(grid) + 1):
            count = local_count(T, grid, kt, ks)
            if count <= cap:
                key = (-count, min(kt, T) * min(ks, grid[0]) * min(ks, grid[1]), kt, ks)
                best = key if best is None or key < best else best
    assert best is not None  # kt = T, ks = max(grid) always gives one window
    n_local = -best[0]
    return HiComPlan(kt=best[2], ks=best[3], n_local=n_local, n_global=budget - n_local)


def sincos_3d(T: int, grid: tuple[int, int], dim: int) -> Tensor:
    """[T*Hg*Wg, dim] fixed position code: the sum of separate 1-D sin-cos tables for t, h and w (HiCom)."""

    def table(length: int) -> Tensor:
        half = (dim + 1) // 2
        freq = 1.0 / (10000 ** (torch.arange(half, dtype=torch.float64) / half))
        angle = torch.arange(length, dtype=torch.float64)[:, None] * freq[None, :]
        return torch.cat([angle.sin(), angle.cos()], dim=-1)[:, :dim]

    hg, wg = grid
    code = table(T)[:, None, None] + table(hg)[None, :, None] + table(wg)[None, None, :]
    return code.reshape(T * hg * wg, dim).float()


def pooled_text(text_embeds: Tensor, text_mask: Tensor) -> Tensor:
    """Masked mean over the real instruction tokens: [B, L, Dt], [B, L] -> [B, Dt] (zeros if none)."""
    weights = text_mask.to(text_embeds.dtype)[..., None]
    return (text_embeds * weights).sum(1) / weights.sum(1).clamp_min(1.0)


def readout(dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))


# ---------------------------------------------------------------------------------------------- module
@register("hicom")
class HiCom(Reducer):
    """Local (direct) + global (FiLM) instruction-guided compression; see the module docstring."""

    learned = True
    signals = frozenset({"text_embeds", "text_mask"})

    def __init__(
        self,
        budget: int = 120,
        *,
        grid: tuple[int, int] | None = None,
        local_share: float = 0.75,
        global_head_dim: int = 128,
        **geometry: Any,
    ) -> None:
        super().__init__(budget, **geometry)  # dim, frames, tokens_per_frame, text_dim, key_dim
        dim, frames, tokens_per_frame = self.dim, self.frames, self.tokens_per_frame
        if grid is None:
            side = math.isqrt(tokens_per_frame)
            grid = (side, side) if side * side == tokens_per_frame else (1, tokens_per_frame)
        grid = (int(grid[0]), int(grid[1]))
        if grid[0] * grid[1] != tokens_per_frame:
            raise ValueError(f"grid {grid} does not match tokens_per_frame={tokens_per_frame}")
        self.grid = grid
        self.plan = plan_counts(frames, grid, budget, local_share)
        self.register_buffer("window_index", local_window_index(frames, grid, self.plan.kt, self.plan.ks),
                             persistent=False)
        self.register_buffer("position_code", sincos_3d(frames, grid, dim), persistent=False)
        self.text2qk = nn.Sequential(nn.Linear(self.text_dim, dim), nn.GELU(), nn.Linear(dim, dim))
        self.local_readout = readout(dim)
        self.heads = attention_heads(dim, global_head_dim)
        if self.plan.n_global > 0:
            self.global_queries = nn.Parameter(torch.randn(self.plan.n_global, dim) * 0.02)
            self.film = nn.Linear(dim, 2 * dim)
            self.film_norm = nn.LayerNorm(dim)
            self.global_q = nn.Linear(dim, dim)
            self.global_k = nn.Linear(dim, dim, bias=False)
            self.global_v = nn.Linear(dim, dim)
            self.global_out = nn.Linear(dim, dim)
            self.global_readout = readout(dim)

    def check_geometry(self, ctx: Context, d: int) -> None:
        built = (self.frames, self.tokens_per_frame, self.dim, self.grid)
        if (ctx.T, ctx.N, d, tuple(ctx.grid)) != built:
            raise ValueError(
                f"reducer {self.id!r} was built for T={self.frames}, grid={self.grid}, D={self.dim}; "
                f"got T={ctx.T}, grid={tuple(ctx.grid)}, D={d}"
            )
        check_text_signals(ctx, self.text_dim)

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        b, tn, d = tokens.shape
        c = self.text2qk(pooled_text(ctx.text_embeds.to(tokens.dtype), ctx.text_mask))  # [B, D]
        # Local, direct injection: the instruction vector is every window's query. A token's logit c . x is
        # the same in every window that contains it, so score all T*N tokens once and gather per window.
        n_windows, k = self.window_index.shape
        flat_index = self.window_index.reshape(-1)
        logits = (tokens @ c[:, :, None]).squeeze(-1) / math.sqrt(d)  # [B, T*N]
        local_attn = torch.softmax(logits[:, flat_index].reshape(b, n_windows, k), dim=-1)  # [B, W, k]
        windows = tokens.index_select(1, flat_index).reshape(b, n_windows, k, d)
        local = self.local_readout((local_attn[:, :, None, :] @ windows).squeeze(-2))  # [B, W, D]
        source = torch.zeros(b, n_windows, tn, device=tokens.device)
        source.scatter_(-1, self.window_index[None].expand(b, -1, -1), local_attn.detach().float())
        outputs, maps = [local], [source]
        if self.plan.n_global > 0:
            gamma, beta = self.film(c).chunk(2, dim=-1)
            q = self.film_norm(self.global_queries * (1 + gamma[:, None]) + beta[:, None])  # [B, G, D]
            keys_values = tokens + self.position_code.to(tokens.dtype)
            attended, attn = reassociated_cross_attention(
                split_heads(self.global_q(q), self.heads), keys_values, self.global_k.weight,
                self.global_v.weight, self.global_v.bias)
            outputs.append(self.global_readout(q + self.global_out(merge_heads(attended))))
            maps.append(attn.detach().float().mean(1))
        ctx.source_index = torch.full((b, self.budget), -1, dtype=torch.long, device=tokens.device)
        ctx.source_map = torch.cat(maps, dim=1)
        return torch.cat(outputs, dim=1)

    def macs(self, T: int, N: int, D: int) -> int:
        """MACs of one call, batch 1 (the plan is the construction one; T, N, D must match it)."""
        w, k = self.window_index.shape
        total = self.text_dim * D + D * D  # text2qk
        total += T * N * D + w * k * D + w * 2 * D * D  # local token logits, weighted sums, readout
        g = self.plan.n_global
        if g > 0:
            total += D * 2 * D + g * D * D  # FiLM, q projection
            total += reassociated_cross_attention_macs(g, T * N, D, D, self.heads)
            total += g * D * D + g * 2 * D * D  # out projection, readout
        return total

