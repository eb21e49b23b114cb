"""SToRM's importance predictor (paper §III-B-1, eqs. 1-8) and the Transformer alternative (Table IV).

Input is the eq.-1 token matrix Z~ = LayerNorm(concat of the T frames), frame-major; output one score
per token:

    z_tilde [B, T*N, D]  ->  scores [B, T*N]

MLP-Mixer predictor (the paper's), L blocks, each block (eqs. 1-7):
    Z~    = LayerNorm(X)                         (block 1: the shared eq.-1 Z~ is the input itself)
    H_tau = Z~_tau + W2 GELU(W1 Z~_W(tau))        token mixing, per channel, W1/W2 shared over tau
    U     = H~ + W4 GELU(W3 H~),  H~ = LayerNorm(H)   channel mixing, per token
and eq. 8: s = W5 U. Shapes of the token-mixing MLP:
    window (eq. 2):  Z~_W(tau) [|W|*N, D], W1 in R^{2|W|N x |W|N}, W2 in R^{N x 2|W|N}
    no window:       Z~        [T*N, D],   W1 in R^{2TN x TN},     W2 in R^{TN x 2TN}
W(tau) = (tau - l*k, ..., tau, ..., tau + l*k) in steps of the dilation k, with replication padding
(indices clamped to the valid frames), so |W| = 2l+1 for every tau (`window_frame_indices`).
All T windows are mixed in one batched matmul (no Python loop over frames).

Choices where the paper is silent or that deviate from MLP-Mixer (stated, see docs/reducers-learned.md):
- The residuals add the *normalised* inputs (Z~ in eq. 3, H~ in eq. 7), exactly as the equations write
  them; MLP-Mixer adds the un-normalised input.
- No biases in W1..W5, as the equations write them (LayerNorms keep their affine parameters).
- The Transformer predictor ("four encoding blocks", Vaswani et al.) is ours: pre-LN blocks of width D,
  heads of 64 channels (D_head of the ACM), FFN width `ffn_ratio * D` with ffn_ratio = 2 by default (the
  mixer's channel-MLP width, so the two predictors differ only in how tokens are mixed), learned
  frame + token position embeddings (attention is permutation-invariant, the mixer is not), a final
  LayerNorm, then W5. Windowed: the N tokens of frame tau attend to the |W|*N tokens of its window frames
  (the same eq.-2 windows); no window: full self-attention over all T*N tokens.

Attention is written as explicit matmuls so that fvcore counts it (it counts SDPA as 0). `macs()` of each
predictor equals fvcore's count of its forward with the LayerNorm handle zeroed
(tests/reducers/test_storm_macs.py). `predictor_cost_sweep()` tabulates MACs (and optionally 1-thread
latency) over T for the four predictor designs; command: `python benchmarks/learned_reducers_cost.py sweep`.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

PredictorKind = Literal["mixer", "transformer"]


# ---------------------------------------------------------------------------------------------- windows
def window_frame_indices(frames: int, radius: int = 1, dilation: int = 2) -> Tensor:
    """Eq. 2 with replication padding, 0-based: row tau holds the frames of W(tau), shape [T, 2*radius+1].

    W(tau) = (tau - radius*dilation, ..., tau, ..., tau + radius*dilation) in steps of `dilation`;
    out-of-range frames are replaced by the nearest valid one (clamped to [0, T-1]).
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if radius < 1:
        raise ValueError(f"window radius must be >= 1 (paper: l in N>0), got {radius}")
    if not 1 <= dilation <= radius + 1:
        raise ValueError(f"dilation must be in [1, radius+1] (paper: kappa in N[1, l+1]), got {dilation}")
    offsets = torch.arange(-radius, radius + 1) * dilation
    return (torch.arange(frames)[:, None] + offsets[None, :]).clamp(0, frames - 1)


def gather_windows(x: Tensor, window_index: Tensor) -> Tensor:
    """x [B, G, n, C], window_index [G, W] -> [B, G, W*n, C]: the window frames' tokens, concatenated."""
    b, g, n, c = x.shape
    return x[:, window_index].reshape(b, g, window_index.shape[1] * n, c)


def attention_heads(dim: int, head_dim: int = 64) -> int:
    """Number of heads of width ~head_dim that divides dim (at least 1; dim < head_dim gives one head)."""
    heads = max(1, dim // head_dim)
    while dim % heads:
        heads -= 1
    return heads


@dataclass(frozen=True)
class PredictorConfig:
    """Geometry and widths of an importance predictor. `window=False` mixes all T*N tokens at once."""

    frames: int
    tokens_per_frame: int
    dim: int
    kind: PredictorKind = "mixer"
    window: bool = True
    depth: int = 4  # L
    radius: int = 1  # l
    dilation: int = 2  # kappa
    head_dim: int = 64  # Transformer predictor only
    ffn_ratio: int = 2  # Transformer predictor only: FFN width = ffn_ratio * D

    def __post_init__(self) -> None:
        if self.kind not in ("mixer", "transformer"):
            raise ValueError(f"predictor kind must be 'mixer' or 'transformer', got {self.kind!r}")
        for name in ("frames", "tokens_per_frame", "dim", "depth", "head_dim", "ffn_ratio"):
            if getattr(self, name) < 1:
                raise ValueError(f"predictor {name} must be >= 1, got {getattr(self, name)}")
        if self.window:
            window_frame_indices(1, self.radius, self.dilation)  # validates radius / dilation

    @property
    def groups(self) -> int:
        """How many token groups are mixed independently: T windows, or one group of all T*N tokens."""
        return self.frames if self.window else 1

    @property
    def group_tokens(self) -> int:
        return self.tokens_per_frame if self.window else self.frames * self.tokens_per_frame

    @property
    def window_size(self) -> int:
        return 2 * self.radius + 1 if self.window else 1

    def window_index(self) -> Tensor:
        if self.window:
            return window_frame_indices(self.frames, self.radius, self.dilation)
        return torch.zeros(1, 1, dtype=torch.long)


# ---------------------------------------------------------------------------------------------- MLP-Mixer
class MixerBlock(nn.Module):
    """One block of eqs. 1-7 on grouped tokens x [B, G, n, D] (G windows of n tokens)."""

    def __init__(self, cfg: PredictorConfig, normalise_input: bool) -> None:
        super().__init__()
        window_tokens = cfg.window_size * cfg.group_tokens
        d = cfg.dim
        self.norm_in = nn.LayerNorm(d) if normalise_input else nn.Identity()  # eq. 1
        self.token_fc1 = nn.Linear(window_tokens, 2 * window_tokens, bias=False)  # W1
        self.token_fc2 = nn.Linear(2 * window_tokens, cfg.group_tokens, bias=False)  # W2
        self.norm_mid = nn.LayerNorm(d)  # eq. 6
        self.channel_fc1 = nn.Linear(d, 2 * d, bias=False)  # W3
        self.channel_fc2 = nn.Linear(2 * d, d, bias=False)  # W4

    def forward(self, x: Tensor, window_index: Tensor) -> Tensor:
        z = self.norm_in(x)
        zw = gather_windows(z, window_index).transpose(-1, -2)  # [B, G, D, |W| n]: mix along tokens
        h = z + self.token_fc2(F.gelu(self.token_fc1(zw))).transpose(-1, -2)  # eq. 3
        ht = self.norm_mid(h)
        return ht + self.channel_fc2(F.gelu(self.channel_fc1(ht)))  # eq. 7


# ---------------------------------------------------------------------------------------------- Transformer
class WindowAttentionBlock(nn.Module):
    """Pre-LN Transformer encoder block; queries of group g attend to the tokens of its window frames."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d = cfg.dim
        self.heads = attention_heads(d, cfg.head_dim)
        self.norm_attn = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.norm_ffn = nn.LayerNorm(d)
        self.ffn_fc1 = nn.Linear(d, cfg.ffn_ratio * d)
        self.ffn_fc2 = nn.Linear(cfg.ffn_ratio * d, d)

    def forward(self, x: Tensor, window_index: Tensor) -> Tensor:
        b, g, n, d = x.shape
        h, dh = self.heads, d // self.heads
        q, k, v = self.qkv(self.norm_attn(x)).chunk(3, dim=-1)  # each [B, G, n, D]
        q = q.reshape(b, g, n, h, dh).transpose(2, 3)  # [B, G, h, n, dh]
        k = gather_windows(k, window_index).reshape(b, g, -1, h, dh).transpose(2, 3)  # [B, G, h, |W|n, dh]
        v = gather_windows(v, window_index).reshape(b, g, -1, h, dh).transpose(2, 3)
        attn = torch.softmax((q @ k.transpose(-1, -2)) / math.sqrt(dh), dim=-1)
        y = (attn @ v).transpose(2, 3).reshape(b, g, n, d)
        x = x + self.out(y)
        return x + self.ffn_fc2(F.gelu(self.ffn_fc1(self.norm_ffn(x))))


# ---------------------------------------------------------------------------------------------- predictor
class ImportancePredictor(nn.Module):
    """Scores every token: z_tilde [B, T*N, D] (already eq.-1 normalised) -> [B, T*N]."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.register_buffer("window_index", cfg.window_index(), persistent=False)
        if cfg.kind == "mixer":
            # Block 1 reads the shared eq.-1 Z~ directly; blocks 2..L start with their own LayerNorm.
            self.blocks = nn.ModuleList(MixerBlock(cfg, normalise_input=i > 0) for i in range(cfg.depth))
            self.final_norm: nn.Module = nn.Identity()
            self.score = nn.Linear(cfg.dim, 1, bias=False)  # W5
        else:
            self.frame_pos = nn.Parameter(torch.randn(cfg.frames, cfg.dim) * 0.02)
            self.token_pos = nn.Parameter(torch.randn(cfg.tokens_per_frame, cfg.dim) * 0.02)
            self.blocks = nn.ModuleList(WindowAttentionBlock(cfg) for _ in range(cfg.depth))
            # No offsets before the score (as eq. 8's s = W5 U): a constant shift never changes the per-frame
            # top-K, and under the l1 score loss its gradient is only the sign balance of the residuals.
            self.final_norm = nn.LayerNorm(cfg.dim, bias=False)
            self.score = nn.Linear(cfg.dim, 1, bias=False)

    def forward(self, z_tilde: Tensor) -> Tensor:
        cfg = self.cfg
        b, tn, d = z_tilde.shape
        if tn != cfg.frames * cfg.tokens_per_frame or d != cfg.dim:
            raise ValueError(
                f"predictor was built for [B, {cfg.frames * cfg.tokens_per_frame}, {cfg.dim}], "
                f"got {tuple(z_tilde.shape)}"
            )
        x = z_tilde
        if cfg.kind == "transformer":
            pos = self.frame_pos[:, None, :] + self.token_pos[None, :, :]  # [T, N, D]
            x = x + pos.reshape(tn, d)
        x = x.reshape(b, cfg.groups, cfg.group_tokens, d)
        for block in self.blocks:
            x = block(x, self.window_index)
        return self.score(self.final_norm(x.reshape(b, tn, d))).squeeze(-1)

    def macs(self) -> int:
        c = self.cfg
        return predictor_macs(c.kind, c.window, c.frames, c.tokens_per_frame, c.dim, depth=c.depth,
                              radius=c.radius, ffn_ratio=c.ffn_ratio)


# ---------------------------------------------------------------------------------------------- costs
def predictor_macs(kind: PredictorKind, window: bool, T: int, N: int, D: int, *, depth: int = 4,
                   radius: int = 1, ffn_ratio: int = 2) -> int:
    """Multiply-accumulates of one predictor forward, batch 1 (fvcore convention; norms, GELU, softmax
    and additions not counted)."""
    tn = T * N
    groups, n = (T, N) if window else (1, tn)
    w = 2 * radius + 1 if window else 1
    if kind == "mixer":
        token_mix = groups * D * (w * n * 2 * w * n + 2 * w * n * n)  # W1, W2 per channel and window
        channel_mix = tn * (D * 2 * D + 2 * D * D)  # W3, W4 per token
        per_block = token_mix + channel_mix
    elif kind == "transformer":
        projections = tn * 4 * D * D  # qkv + out
        attention = 2 * tn * (w * n) * D  # QK^T and AV, each query against |W| n keys
        ffn = tn * 2 * D * ffn_ratio * D
        per_block = projections + attention + ffn
    else:
        raise ValueError(f"unknown predictor kind {kind!r}")
    return depth * per_block + tn * D  # + W5


def predictor_parameters(kind: PredictorKind, window: bool, T: int, N: int, D: int, *, depth: int = 4,
                         radius: int = 1, ffn_ratio: int = 2) -> int:
    """Parameter count, computed without building the module (the no-window mixer at T=30 has 144 M)."""
    tn = T * N
    n = N if window else tn
    w = 2 * radius + 1 if window else 1
    if kind == "mixer":
        per_block = (w * n * 2 * w * n + 2 * w * n * n) + 4 * D * D + 2 * D  # W1, W2, W3, W4, LN(6)
        return depth * per_block + (depth - 1) * 2 * D + D  # LN(1) of blocks 2..L, W5
    per_block = (4 * D * D + 4 * D) + (2 * ffn_ratio * D * D + ffn_ratio * D + D) + 4 * D
    return depth * per_block + (T + N) * D + D + D  # positions, final LN scale, W5 (no biases)


def _median_latency_ms(module: nn.Module, x: Tensor, warmup: int, iters: int) -> float:
    with torch.inference_mode():
        for _ in range(warmup):
            module(x)
        times = []
        for _ in range(iters):
            t0 = time.perf_counter_ns()
            module(x)
            times.append((time.perf_counter_ns() - t0) / 1e6)
    return statistics.median(times)


def predictor_cost_sweep(frames: Sequence[int] = (2, 4, 8, 16, 30), tokens_per_frame: int = 100,
                         dim: int = 256, *, latency: bool = False, latency_max_macs: float = 5e10,
                         warmup: int = 2, iters: int = 5, seed: int = 0) -> list[dict[str, object]]:
    """MACs (and, with latency=True, median 1-thread forward latency) of the four predictor designs over T.

    Returns one row per (design, T): design, kind, window, T, N, D, macs, gmacs, params, latency_ms (None when
    not measured, or when the design exceeds `latency_max_macs`). Sets torch to 1 thread when timing.
    """
    designs: list[tuple[str, PredictorKind, bool]] = [
        ("mixer+window", "mixer", True),
        ("mixer", "mixer", False),
        ("transformer+window", "transformer", True),
        ("transformer", "transformer", False),
    ]
    if latency:
        torch.set_num_threads(1)
    rows: list[dict[str, object]] = []
    for name, kind, window in designs:
        for t in frames:
            macs = predictor_macs(kind, window, t, tokens_per_frame, dim)
            row: dict[str, object] = {
                "design": name, "kind": kind, "window": window, "T": t, "N": tokens_per_frame, "D": dim,
                "macs": macs, "gmacs": macs / 1e9,
                "params": predictor_parameters(kind, window, t, tokens_per_frame, dim), "latency_ms": None,
            }
            if latency and macs <= latency_max_macs:
                torch.manual_seed(seed)
                cfg = PredictorConfig(t, tokens_per_frame, dim, kind=kind, window=window)
                module = ImportancePredictor(cfg)
                x = torch.randn(1, t * tokens_per_frame, dim)
                row["latency_ms"] = _median_latency_ms(module.eval(), x, warmup, iters)
                del module
            rows.append(row)
    return rows
