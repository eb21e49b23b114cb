"""Q-Former (BLIP-2, Li et al. 2023) as LMDrive uses it (Shao et al. 2024): learned queries per frame,
instruction-aware (InstructBLIP-style), sized for this harness.

    tokens       [B, T*N, D]  -> LayerNorm (LMDrive's ln_vision) -> per frame [B, T, N, D]
    text_embeds  [B, L, Dt]   -> Linear(Dt, H) + learned positions          (ctx.text_embeds, ctx.text_mask)
    queries      [M_max, H]   learned, no position embedding; frame tau uses the first K_tau of them
    layers       self-attention over [queries; text] -> cross-attention to the frame's tokens
                 (every `cross_attention_freq`-th layer, from layer 0) -> separate query / text FFNs
                 (post-LN, BERT style)
    output       query positions -> Linear(H, D) -> [B, budget, D], frame-major

K_tau = frame_budgets(budget, T) (LMDrive: 4 queries per frame, T=30 -> 120). All B*T frames run as one
batch. Queries beyond K_tau are masked out as attention keys, so a frame with fewer queries computes
exactly what a Q-Former with K_tau queries would. Every output is a learned query: `ctx.source_index` is -1.

How this differs from LMDrive's Q-Former (LAVIS `Blip2Base.init_Qformer`, `drive_models/drive.py`):
- Size: hidden H = min(D, 128) (not BERT-base's 768), 2 layers (not 12), heads of 64 channels, FFN 4H,
  cross-attention in layer 0 (cross_attention_freq = 2 as in LMDrive: layers 0, 2, ...). Sized so that one
  call at the paper geometry (B=1, T=30, N=100, D=256 -> 120) stays within ~10 ms on one CPU thread: H = D,
  4 layers measured ~25 ms and H = 128, 4 layers ~10-12 ms on this machine (docs/reducers-learned.md);
  `hidden`, `layers`, `ffn_ratio`, `cross_attention_freq` are hparams. Trained from scratch (BERT-style
  N(0, 0.02) init) instead of starting from bert-base-uncased weights.
- Text: the instruction arrives as the LLM's own token embeddings (ctx.text_embeds) through a learned
  Linear(Dt, H), not through a resized BERT word-embedding table over LLaMA token ids.
- Text stream: in LMDrive the instruction is repeated for every frame and text and queries attend to each
  other in both directions, i.e. the text stack runs T times. Here text positions attend only to text
  (queries still attend to queries and text), so the text stream is the same for every frame and runs once
  per sample: T times cheaper. The last layer has no text FFN (its text output would be unused).
- Cross-attention is computed in the re-associated form (q W_k) x^T and (a x) W_v^T (W = nn.Linear weights),
  mathematically equal to q (x W_k^T)^T and a (x W_v^T) (the key bias, which cancels in the softmax, is
  dropped) and ~10x cheaper when a frame has few queries (M << N). No dropout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .api import Context, Reducer, frame_budgets
from .registry import register
from .storm_predictor import attention_heads


# ---------------------------------------------------------------------------------------------- attention
def split_heads(x: Tensor, heads: int) -> Tensor:
    """[..., n, H] -> [..., heads, n, H // heads]."""
    *lead, n, h = x.shape
    return x.reshape(*lead, n, heads, h // heads).transpose(-2, -3)


def merge_heads(x: Tensor) -> Tensor:
    """[..., heads, n, dh] -> [..., n, heads * dh]."""
    *lead, heads, n, dh = x.shape
    return x.transpose(-2, -3).reshape(*lead, n, heads * dh)


def masked_attention(q: Tensor, k: Tensor, v: Tensor, key_mask: Tensor | None = None) -> Tensor:
    """softmax(q k^T / sqrt(dh)) v with explicit matmuls (fvcore counts them; it counts SDPA as 0).

    q [..., h, n, dh], k / v [..., h, m, dh], key_mask [..., m] bool (True = attend). A finite fill keeps
    rows with no valid key finite; a masked key gets weight exactly 0, so its value cannot leak.
    """
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask[..., None, None, :], torch.finfo(scores.dtype).min)
    return torch.softmax(scores, dim=-1) @ v


def reassociated_cross_attention(q: Tensor, x: Tensor, w_k: Tensor, w_v: Tensor, b_v: Tensor | None,
                                 key_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Multi-head cross-attention of a few queries over many tokens, keys/values never materialised.

    q [..., h, M, dh] projected queries; x [..., n, Dx] tokens; w_k, w_v [h*dh, Dx] nn.Linear weights of the
    key/value projections (no key bias: it adds a per-query constant that cancels in the softmax); b_v [h*dh]
    or None; key_mask [..., n]. With W_h the head's rows of a weight, q_h (x W_k,h^T)^T = (q_h W_k,h) x^T and
    a (x W_v,h^T + b) = (a x) W_v,h^T + b (rows of a sum to 1), so this
    equals standard attention at 2*M*h*dh*Dx + 2*h*M*n*Dx MACs instead of 2*n*Dx*h*dh + 2*M*n*h*dh.
    Heads are folded into the query axis so that no operand is broadcast (a broadcast matmul copies x per
    head).
    Returns (output [..., h, M, dh], attention [..., h, M, n]).
    """
    *lead, h, m, dh = q.shape
    n, dx = x.shape[-2:]
    p = math.prod(lead)
    x = x.reshape(p, n, dx)
    per_head = q.reshape(p, h, m, dh).transpose(0, 1).reshape(h, p * m, dh)
    qk = torch.bmm(per_head, w_k.reshape(h, dh, dx))  # [h, P*M, Dx]: each head's query in token space
    qk = qk.reshape(h, p, m, dx).transpose(0, 1).reshape(p, h * m, dx)
    scores = torch.bmm(qk, x.transpose(1, 2)) / math.sqrt(dh)  # [P, h*M, n]
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask.reshape(p, 1, n), torch.finfo(scores.dtype).min)
    attn = torch.softmax(scores, dim=-1)
    ax = torch.bmm(attn, x).reshape(p, h, m, dx).transpose(0, 1).reshape(h, p * m, dx)
    out = torch.bmm(ax, w_v.reshape(h, dh, dx).transpose(1, 2))  # [h, P*M, dh]
    out = out.reshape(h, p, m, dh).transpose(0, 1).reshape(*lead, h, m, dh)
    if b_v is not None:
        out = out + b_v.reshape(h, 1, dh)
    return out, attn.reshape(*lead, h, m, n)


def reassociated_cross_attention_macs(M: int, n: int, dx: int, hidden: int, heads: int) -> int:
    """MACs of `reassociated_cross_attention` for one sequence of M queries over n tokens."""
    return 2 * M * hidden * dx + 2 * heads * M * n * dx  # q W_k and a x W_v; scores and a x


# ---------------------------------------------------------------------------------------------- layers
class FeedForward(nn.Module):
    """Post-LN BERT FFN: LN(x + W2 GELU(W1 x))."""

    def __init__(self, hidden: int, inner: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(hidden, inner)
        self.fc2 = nn.Linear(inner, hidden)
        self.norm = nn.LayerNorm(hidden)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x + self.fc2(F.gelu(self.fc1(x))))


class QFormerLayer(nn.Module):
    """Self-attention over [queries; text] (text sees only text), optional cross-attention, FFNs."""

    def __init__(self, hidden: int, vision_dim: int, heads: int, ffn_ratio: int, cross: bool,
                 update_text: bool) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(hidden, 3 * hidden)  # shared by query and text positions, as in BERT
        self.attn_out = nn.Linear(hidden, hidden)
        self.attn_norm = nn.LayerNorm(hidden)
        self.cross = cross
        if cross:
            self.cross_q = nn.Linear(hidden, hidden)
            self.cross_k = nn.Linear(vision_dim, hidden, bias=False)
            self.cross_v = nn.Linear(vision_dim, hidden)
            self.cross_out = nn.Linear(hidden, hidden)
            self.cross_norm = nn.LayerNorm(hidden)
        self.ffn_query = FeedForward(hidden, ffn_ratio * hidden)
        self.update_text = update_text
        if update_text:
            self.ffn_text = FeedForward(hidden, ffn_ratio * hidden)

    def forward(self, queries: Tensor, text: Tensor, key_mask: Tensor, text_mask: Tensor,
                vision: Tensor) -> tuple[Tensor, Tensor]:
        """queries [B, T, M, H], text [B, L, H], key_mask [B, T, M+L] (queries then text), text_mask [B, L],
        vision [B, T, N, Dv]."""
        b, t = queries.shape[:2]
        heads = self.heads
        q_q, k_q, v_q = (split_heads(y, heads) for y in self.qkv(queries).chunk(3, dim=-1))  # [B,T,h,M,dh]
        q_t, k_t, v_t = (split_heads(y, heads) for y in self.qkv(text).chunk(3, dim=-1))  # [B,h,L,dh]
        keys = torch.cat([k_q, k_t[:, None].expand(b, t, *k_t.shape[1:])], dim=-2)
        values = torch.cat([v_q, v_t[:, None].expand(b, t, *v_t.shape[1:])], dim=-2)
        y = merge_heads(masked_attention(q_q, keys, values, key_mask))
        queries = self.attn_norm(queries + self.attn_out(y))
        if self.update_text:
            y_t = merge_heads(masked_attention(q_t, k_t, v_t, text_mask))
            text = self.attn_norm(text + self.attn_out(y_t))
        if self.cross:
            cq = split_heads(self.cross_q(queries), heads)
            y, _ = reassociated_cross_attention(cq, vision, self.cross_k.weight, self.cross_v.weight,
                                                self.cross_v.bias)
            queries = self.cross_norm(queries + self.cross_out(merge_heads(y)))
        queries = self.ffn_query(queries)
        if self.update_text:
            text = self.ffn_text(text)
        return queries, text


@dataclass(frozen=True)
class QFormerConfig:
    hidden: int  # H (default: min(D, 128), sized for the 10 ms CPU budget at the paper geometry)
    layers: int = 2
    head_dim: int = 64
    ffn_ratio: int = 4
    cross_attention_freq: int = 2
    max_text_len: int = 64  # LMDrive's max_txt_len

    def __post_init__(self) -> None:
        for name in ("hidden", "layers", "head_dim", "ffn_ratio", "cross_attention_freq", "max_text_len"):
            if getattr(self, name) < 1:
                raise ValueError(f"qformer {name} must be >= 1, got {getattr(self, name)}")


def check_text_signals(ctx: Context, text_dim: int, max_len: int | None = None) -> None:
    """ValueError naming the problem if ctx.text_embeds / ctx.text_mask are malformed (the base class has
    already checked that both are present and match the tokens' batch size)."""
    emb, mask = ctx.text_embeds, ctx.text_mask
    if emb is None or mask is None:
        return
    if emb.dim() != 3 or emb.shape[2] != text_dim:
        raise ValueError(f"ctx.text_embeds must be [B, L, Dt={text_dim}], got {tuple(emb.shape)}")
    if max_len is not None and emb.shape[1] > max_len:
        raise ValueError(f"ctx.text_embeds has L={emb.shape[1]} tokens, more than max_text_len={max_len}")
    if tuple(mask.shape) != tuple(emb.shape[:2]):
        raise ValueError(f"ctx.text_mask must be [B, L] = {tuple(emb.shape[:2])}, got {tuple(mask.shape)}")
    if mask.dtype != torch.bool:
        raise ValueError(f"ctx.text_mask must be a bool tensor, got {mask.dtype}")
    if not torch.isfinite(emb).all():
        raise ValueError("ctx.text_embeds contain NaN or inf")


@register("qformer")
class QFormer(Reducer):
    """LMDrive-style instruction-aware Q-Former; see the module docstring."""

    learned = True
    signals = frozenset({"text_embeds", "text_mask"})

    def __init__(
        self,
        budget: int = 120,
        *,
        hidden: int | None = None,
        layers: int = 2,
        head_dim: int = 64,
        ffn_ratio: int = 4,
        cross_attention_freq: int = 2,
        max_text_len: int = 64,
        **geometry: Any,
    ) -> None:
        super().__init__(budget, **geometry)  # dim, frames, tokens_per_frame, text_dim, key_dim
        dim, frames = self.dim, self.frames
        cfg = QFormerConfig(min(dim, 128) if hidden is None else hidden, layers, head_dim, ffn_ratio,
                            cross_attention_freq, max_text_len)
        self.cfg = cfg
        self.heads = attention_heads(cfg.hidden, cfg.head_dim)
        budgets = frame_budgets(budget, frames)
        self.max_queries = max(budgets)
        query_mask = torch.arange(self.max_queries)[None, :] < torch.tensor(budgets)[:, None]  # [T, M_max]
        self.register_buffer("query_mask", query_mask, persistent=False)
        self.ln_vision = nn.LayerNorm(dim)
        self.query_tokens = nn.Parameter(torch.zeros(self.max_queries, cfg.hidden))
        self.text_proj = nn.Linear(self.text_dim, cfg.hidden)
        self.text_pos = nn.Parameter(torch.zeros(cfg.max_text_len, cfg.hidden))
        self.embed_norm = nn.LayerNorm(cfg.hidden)
        self.layers = nn.ModuleList(
            QFormerLayer(cfg.hidden, dim, self.heads, cfg.ffn_ratio, cross=i % cfg.cross_attention_freq == 0,
                         update_text=i < cfg.layers - 1)
            for i in range(cfg.layers)
        )
        self.out_proj = nn.Linear(cfg.hidden, dim)
        self.apply(_bert_init)
        nn.init.normal_(self.query_tokens, std=0.02)
        nn.init.normal_(self.text_pos, std=0.02)

    def check_geometry(self, ctx: Context, d: int) -> None:
        if (ctx.T, ctx.N, d) != (self.frames, self.tokens_per_frame, self.dim):
            raise ValueError(
                f"reducer {self.id!r} was built for T={self.frames}, N={self.tokens_per_frame}, "
                f"D={self.dim}; got T={ctx.T}, N={ctx.N}, D={d}"
            )
        check_text_signals(ctx, self.text_dim, self.cfg.max_text_len)

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        b, _, d = tokens.shape
        t, n = ctx.T, ctx.N
        vision = self.ln_vision(tokens).reshape(b, t, n, d)
        emb = ctx.text_embeds.to(tokens.dtype)
        length = emb.shape[1]
        text = self.embed_norm(self.text_proj(emb) + self.text_pos[:length])
        queries = self.embed_norm(self.query_tokens).expand(b, t, -1, -1)
        m = self.max_queries
        # [B, T, M+L]: padding queries and padding text are never attended.
        key_mask = torch.cat(
            [self.query_mask[None].expand(b, t, m), ctx.text_mask[:, None].expand(b, t, length)], dim=-1
        )
        for layer in self.layers:
            queries, text = layer(queries, text, key_mask, ctx.text_mask, vision)
        out = self.out_proj(queries)[:, self.query_mask]  # [B, budget, D], frame-major
        ctx.source_index = torch.full((b, self.budget), -1, dtype=torch.long, device=tokens.device)
        return out

    def macs(self, T: int, N: int, D: int, text_len: int | None = None) -> int:
        """MACs of one call, batch 1, for `text_len` instruction tokens (default: max_text_len, the padded
        upper bound; pass the padded length the harness feeds)."""
        cfg, h = self.cfg, self.heads
        hid, m = cfg.hidden, max(frame_budgets(self.budget, T))
        length = cfg.max_text_len if text_len is None else text_len
        frames_q = T * m  # query positions over all frames (padding queries included: they are computed)
        total = length * self.text_dim * hid  # text projection
        for layer in self.layers:
            total += (frames_q + length) * hid * 3 * hid  # qkv on queries and text
            total += 2 * frames_q * (m + length) * hid  # query attention over [queries; text]
            total += frames_q * hid * hid  # attention output
            if layer.update_text:
                total += 2 * length * length * hid + length * hid * hid  # text self-attention + output
                total += length * 2 * hid * cfg.ffn_ratio * hid  # text FFN
            if layer.cross:
                total += 2 * frames_q * hid * hid  # cross q + out projections
                total += T * reassociated_cross_attention_macs(m, N, D, hid, h)
            total += frames_q * 2 * hid * cfg.ffn_ratio * hid  # query FFN
        return total + frames_q * hid * D  # output projection


def _bert_init(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
