"""SToRM's anchor-context merging (ACM, paper §III-B-2, eqs. 9-11) and its Table-V variants.

Per frame tau, with per-frame budgets K_tau (`frame_budgets`; at most two distinct values):

    categorisation   anchors A_tau = top-K_tau rows of Z~_tau by score s_tau     [K, D]
                     context C_tau = the other N - K_tau rows                    [N-K, D]
    eq. 9            Q = LN(A) W_Q,  K = LN(C) W_K,  V = LN(C) W_V                W_* in R^{D x D_head}
    eq. 10           M = Gumbel-Softmax(Q K^T / sqrt(D_head))                     [K, N-K], softmax over
                     the anchors (dim -2) for each context token (column)
    hard (ours=paper) M^ = one-hot(argmax over anchors), straight-through: forward M^, backward dM
    eq. 11           A~ = A + (M^ V) W_O                                          W_O in R^{D_head x D}

Variants: merge="soft" uses M (a plain softmax, no Gumbel noise: "the naive attention-based merging" of
Table V) instead of M^; the anchors-only variant (Table V row 1) does not build this module at all.

Vectorised over frames: anchors are padded to K_max = max K_tau and context to N - K_min per frame, with
masks for the padding, so one batched matmul serves all frames even when budgets differ.

Choices where the paper is silent (stated): one LayerNorm shared by A and C; no biases in W_Q, W_K, W_V,
W_O (as eq. 9/11 write them); Gumbel temperature 1.0 by default (GroupViT's); Gumbel noise only in training,
drawn from the context's generator (evaluation is deterministic: argmax of the noiseless logits); anchors
within a frame are output in ascending token order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

MergeMode = Literal["hard", "soft"]


@dataclass
class AnchorSplit:
    """Per-frame anchor / context indices into a frame's N tokens, padded over frames.

    anchor_index  [B, T, K_max]    ascending token index within the frame; rows >= K_tau are padding
    anchor_valid  [T, K_max]       bool, True for the K_tau real anchors of frame tau
    context_index [B, T, N-K_min]  the remaining tokens (descending score); padding columns are anchors
    context_valid [T, N-K_min]     bool, True for real context tokens
    """

    anchor_index: Tensor
    anchor_valid: Tensor
    context_index: Tensor
    context_valid: Tensor


def split_anchors(scores: Tensor, budgets: list[int]) -> AnchorSplit:
    """Importance-based categorisation: scores [B, T, N], budgets K_tau per frame (len T)."""
    b, t, n = scores.shape
    if len(budgets) != t:
        raise ValueError(f"need one budget per frame: {len(budgets)} budgets for T={t}")
    k = torch.tensor(budgets, device=scores.device)
    k_min, k_max = min(budgets), max(budgets)
    if k_max > n:
        raise ValueError(f"per-frame budget {k_max} exceeds the N={n} tokens of a frame")
    # Stable sort: ties go to the lower index, so selection is deterministic (bf16 scores tie often).
    order = torch.sort(scores, dim=-1, descending=True, stable=True).indices  # [B, T, N]
    anchor_valid = torch.arange(k_max, device=scores.device)[None, :] < k[:, None]  # [T, K_max]
    # Ascending token order inside each frame; padding keys (>= N) sort behind the real anchors.
    top = order[..., :k_max]
    key = torch.where(anchor_valid, top, n + torch.arange(k_max, device=scores.device))
    anchor_index = torch.gather(top, -1, key.sort(dim=-1).indices)
    context_valid = (torch.arange(k_min, n, device=scores.device)[None, :] >= k[:, None])  # [T, N-K_min]
    return AnchorSplit(anchor_index, anchor_valid, order[..., k_min:], context_valid)


def gather_tokens(z: Tensor, index: Tensor) -> Tensor:
    """z [B, T, N, D], index [B, T, K] -> [B, T, K, D]."""
    return torch.gather(z, 2, index[..., None].expand(*index.shape, z.shape[-1]))


def gumbel_noise(shape: tuple[int, ...], generator: torch.Generator, device: torch.device,
                 dtype: torch.dtype) -> Tensor:
    """Standard Gumbel samples -log(Exp(1)) (GroupViT's form), drawn on the generator's device."""
    e = torch.empty(shape, device=generator.device, dtype=torch.float32).exponential_(generator=generator)
    return (-e.clamp_min(torch.finfo(torch.float32).tiny).log()).to(device=device, dtype=dtype)


def assignment_weights(logits: Tensor, anchor_valid: Tensor, context_valid: Tensor, mode: MergeMode,
                       temperature: float = 1.0, noise: Tensor | None = None) -> Tensor:
    """Eq. 10 and the hard assignment: logits [..., K, C] -> weights [..., K, C].

    Softmax over anchors (dim -2) for each context column, of (logits + noise) / temperature. mode "hard":
    the straight-through one-hot of the argmax (forward one-hot, backward the softmax's gradient);
    "soft": the softmax itself. Padding anchors never receive a context token; padding columns
    (anchors of a frame with a larger budget) contribute nothing.
    """
    if temperature <= 0:
        raise ValueError(f"Gumbel-Softmax temperature must be > 0, got {temperature}")
    x = logits if noise is None else logits + noise
    # Mask after scaling: a finite fill keeps frames without anchors NaN-free (they are dropped later).
    x = (x / temperature).masked_fill(~anchor_valid[..., :, None], torch.finfo(x.dtype).min)
    soft = torch.softmax(x, dim=-2)
    if mode == "hard":
        hard = F.one_hot(soft.argmax(dim=-2), soft.shape[-2]).movedim(-1, -2).to(soft.dtype)
        # hard + (soft - soft.detach()) is exactly one-hot forward (x - x == 0) with the soft gradient.
        weights = hard + (soft - soft.detach())
    elif mode == "soft":
        weights = soft
    else:
        raise ValueError(f"unknown merge mode {mode!r} (choose 'hard' or 'soft')")
    return weights * context_valid[..., None, :].to(weights.dtype)


class AnchorContextMerge(nn.Module):
    """Eqs. 9-11 for all frames at once: z_tilde [B, T, N, D] -> merged anchors [B, T, K_max, D]."""

    def __init__(self, dim: int, head_dim: int = 64, mode: MergeMode = "hard",
                 temperature: float = 1.0) -> None:
        super().__init__()
        if mode not in ("hard", "soft"):
            raise ValueError(f"unknown merge mode {mode!r} (choose 'hard' or 'soft')")
        if head_dim < 1:
            raise ValueError(f"ACM head_dim must be >= 1, got {head_dim}")
        if temperature <= 0:
            raise ValueError(f"Gumbel-Softmax temperature must be > 0, got {temperature}")
        self.mode: MergeMode = mode
        self.temperature = temperature
        self.head_dim = head_dim
        self.norm = nn.LayerNorm(dim)
        self.w_q = nn.Linear(dim, head_dim, bias=False)
        self.w_k = nn.Linear(dim, head_dim, bias=False)
        self.w_v = nn.Linear(dim, head_dim, bias=False)
        self.w_o = nn.Linear(head_dim, dim, bias=False)

    def forward(self, z_tilde: Tensor, split: AnchorSplit,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Returns (merged anchors [B, T, K_max, D], assignment weights [B, T, K_max, N-K_min]).

        Gumbel noise is added only when `generator` is given (the caller passes it in training, hard mode).
        """
        anchors = gather_tokens(z_tilde, split.anchor_index)
        context = gather_tokens(z_tilde, split.context_index)
        q = self.w_q(self.norm(anchors))
        c = self.norm(context)
        k, v = self.w_k(c), self.w_v(c)
        logits = (q @ k.transpose(-1, -2)) / math.sqrt(self.head_dim)  # [B, T, K_max, N-K_min]
        noise = None
        if generator is not None:
            noise = gumbel_noise(tuple(logits.shape), generator, logits.device, logits.dtype)
        weights = assignment_weights(logits, split.anchor_valid, split.context_valid, self.mode,
                                     self.temperature, noise)
        return anchors + self.w_o(weights @ v), weights

    def macs(self, T: int, N: int, budgets: list[int]) -> int:
        return acm_macs(T, N, self.w_q.in_features, self.head_dim, budgets)


def acm_macs(T: int, N: int, D: int, head_dim: int, budgets: list[int]) -> int:
    """MACs of `AnchorContextMerge.forward` with padded anchors (K_max) and context (N - K_min)."""
    k_max, c = max(budgets), N - min(budgets)
    per_frame = k_max * D * head_dim + 2 * c * D * head_dim + 2 * k_max * c * head_dim + k_max * head_dim * D
    return T * per_frame
