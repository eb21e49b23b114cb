"""The reducer contract: `Context`, `Reducer` and the input checks every reducer shares.

A reducer maps the visual tokens of the last T frames to exactly `budget` tokens:

    tokens  [B, T*N, D]   frame-major: frame t is rows t*N ... t*N+N-1, each frame an Hg x Wg grid
                          in row-major order (N = Hg * Wg)
    output  [B, budget, D]  (the identity reducer `all` returns [B, T*N, D])

`Context` carries the geometry, the optional input signals a method may need, and the slots a method
fills for the harness (which inputs each output came from; auxiliary losses). A method that needs a
signal the context lacks raises a `ValueError` naming it, so a missing hook never degrades silently.

This module imports nothing from `tokenbench`: the reducer library is usable on its own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

# Names of the optional input signals (fields of `Context`). Reducers declare which they need.
SIGNALS: tuple[str, ...] = (
    "text_embeds",  # [B, L, Dt] instruction token embeddings (the LLM's own embedding table)
    "text_mask",  # [B, L] bool, True for real (non-padding) instruction tokens
    "attn_received",  # [B, T*N] attention each token receives in the encoder's last self-attention
    # layer (mean over heads and query positions): our encoder has no CLS token, so this is
    # the stand-in for CLS attention, as in the no-CLS ports (EffiVLM-Bench, vLLM #38888)
    "keys",  # [B, T*N, Dk] head-mean keys of the encoder's last self-attention layer
    "generator",  # torch.Generator for stochastic methods (Random; Gumbel noise in training)
    "pseudo_labels",  # [B, T*N] supervision for learned importance scores (SToRM's auxiliary path)
)


@dataclass
class Context:
    """Geometry, optional input signals, and the slots a reducer fills for the harness.

    Geometry: `T` frames of `N` tokens each, every frame an `grid = (Hg, Wg)` grid (Hg * Wg == N).
    `budget`, if given, must equal the reducer's own budget (a guard against mismatched configs).
    """

    T: int
    N: int
    grid: tuple[int, int] | None = None
    budget: int | None = None
    # --- optional input signals (see SIGNALS) ---
    text_embeds: Tensor | None = None
    text_mask: Tensor | None = None
    attn_received: Tensor | None = None
    keys: Tensor | None = None
    generator: torch.Generator | None = None
    pseudo_labels: Tensor | None = None
    training: bool = False
    # --- filled by the reducer, read by the harness ---
    # [B, budget] long: for each output token, the input index (0 .. T*N-1) that represents it
    # (the kept token, or the anchor / most important member of a merged group); for pictures and
    # positions. Learned-query methods (Q-Former, HiCom) that have no single source leave -1.
    source_index: Tensor | None = None
    # [B, budget, T*N] float: how much each input contributes to each output (rows of a merge
    # matrix, 1/0 for hard selections). Optional; methods that merge fill it when cheap.
    source_map: Tensor | None = None
    # [B, T*N] predicted importance scores, for methods that predict them (SToRM).
    scores: Tensor | None = None
    # Auxiliary losses, already weighted: the harness adds their sum to its task loss.
    aux_losses: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.grid is None:
            side = int(round(self.N**0.5))
            self.grid = (side, side) if side * side == self.N else (1, self.N)
        hg, wg = self.grid
        if hg * wg != self.N:
            raise ValueError(f"Context.grid {self.grid} does not match N={self.N} (Hg*Wg must equal N)")
        if self.T < 1 or self.N < 1:
            raise ValueError(f"Context needs T >= 1 and N >= 1, got T={self.T}, N={self.N}")

    def fresh(self) -> Context:
        """A copy with the output slots cleared (reuse one context for several calls)."""
        return dataclasses.replace(
            self, source_index=None, source_map=None, scores=None, aux_losses={}
        )


def frame_budgets(budget: int, T: int) -> list[int]:
    """Per-frame token counts for methods that reduce frame by frame.

    K = budget // T tokens per frame; the remainder `budget % T` goes one token each to the most
    recent frames (the current frame is the last one, and matters most for the next control step).
    The counts sum to `budget` exactly; with budget < T the oldest frames get 0 tokens.
    """
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    base, rem = divmod(budget, T)
    return [base + (1 if t >= T - rem else 0) for t in range(T)]


class Reducer(nn.Module):
    """Base class of every reducer. Subclasses implement `_reduce` and `macs`.

    Class attributes a subclass sets:
        id:            registry id (set by `@reducers.register`)
        signals:       Context signals needed at inference
        train_signals: extra Context signals needed when `ctx.training` is True
        learned:       True if the reducer has trainable parameters the harness must train
        stochastic:    True if the output depends on `ctx.generator`
        keeps_count:   False only for the identity reducer (output = all T*N tokens)

    Geometry kwargs accepted by every reducer (learned ones size their parameters with them):
        dim (D), frames (T), tokens_per_frame (N), text_dim (width of ctx.text_embeds),
        key_dim (width of ctx.keys, for MAC counts).
    """

    id: ClassVar[str] = ""
    signals: ClassVar[frozenset[str]] = frozenset()
    train_signals: ClassVar[frozenset[str]] = frozenset()
    learned: ClassVar[bool] = False
    stochastic: ClassVar[bool] = False
    keeps_count: ClassVar[bool] = True

    def __init__(
        self,
        budget: int = 120,
        *,
        dim: int = 256,
        frames: int = 30,
        tokens_per_frame: int = 100,
        text_dim: int | None = None,
        key_dim: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(budget, int) or isinstance(budget, bool) or budget < 1:
            raise ValueError(f"budget must be a positive int, got {budget!r}")
        self.budget = budget
        self.dim = dim
        self.frames = frames
        self.tokens_per_frame = tokens_per_frame
        self.text_dim = dim if text_dim is None else text_dim
        # Width of ctx.keys; only cost counts use it (None: assume D, an upper bound).
        self.key_dim = key_dim

    # ------------------------------------------------------------------ public API
    def reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        """Validate the input, reduce, and check the output shape. See the module docstring."""
        self.check_input(tokens, ctx)
        out = self._reduce(tokens, ctx)
        expected = tokens.shape[1] if not self.keeps_count else self.budget
        if out.shape != (tokens.shape[0], expected, tokens.shape[2]):
            raise RuntimeError(
                f"reducer {self.id!r} returned {tuple(out.shape)}, expected "
                f"{(tokens.shape[0], expected, tokens.shape[2])} (a bug in the reducer)"
            )
        return out

    def forward(self, tokens: Tensor, ctx: Context) -> Tensor:  # nn.Module call == reduce
        return self.reduce(tokens, ctx)

    def output_count(self, T: int, N: int) -> int:
        """How many tokens `reduce` returns for T frames of N tokens."""
        return self.budget if self.keeps_count else T * N

    def macs(self, T: int, N: int, D: int) -> int:
        """Multiply-accumulates of one `reduce` call (batch 1), fvcore convention (1 FMA = 1).

        Counts matmul-type work (linear layers, similarity and attention products, distances);
        like fvcore it ignores elementwise ops, sorting and top-k. Subclasses override.
        """
        return 0

    def importance_predictor_macs(self, T: int, N: int, D: int) -> int | None:
        """MACs of the reducer's learned importance predictor alone (batch 1, as `macs`), or None when
        it has none. Reports plot it against T (SToRM Table VI); a subclass with a predictor overrides."""
        return None

    def training_key(self) -> dict[str, Any]:
        """Hyperparameters beyond id and budget that change what training this reducer produces, for
        checkpoint hashes: a checkpoint trained under other values is then refused, not reused. {} (the
        default) when the construction defaults are all there is; a subclass with such a choice overrides."""
        return {}

    def required_signals(self, training: bool) -> frozenset[str]:
        return self.signals | (self.train_signals if training else frozenset())

    # ------------------------------------------------------------------ checks
    def check_input(self, tokens: Tensor, ctx: Context) -> None:
        """Raise ValueError naming the problem: rank, token count, budget, non-finite values, signals."""
        if not isinstance(tokens, Tensor):
            raise ValueError(f"tokens must be a torch.Tensor, got {type(tokens).__name__}")
        if tokens.dim() != 3:
            raise ValueError(f"tokens must have rank 3 [B, T*N, D], got shape {tuple(tokens.shape)}")
        b, tn, d = tokens.shape
        if tn != ctx.T * ctx.N:
            raise ValueError(
                f"tokens have {tn} rows but ctx says T*N = {ctx.T}*{ctx.N} = {ctx.T * ctx.N}"
            )
        if b < 1 or d < 1:
            raise ValueError(f"tokens must have B >= 1 and D >= 1, got shape {tuple(tokens.shape)}")
        if ctx.budget is not None and ctx.budget != self.budget:
            raise ValueError(f"ctx.budget={ctx.budget} differs from the reducer's budget={self.budget}")
        if self.keeps_count and not 1 <= self.budget <= tn:
            raise ValueError(f"budget must be in [1, T*N={tn}], got {self.budget}")
        # A sum is finite iff every entry is (barring overflow), and is ~40x cheaper than a full
        # elementwise check; only a non-finite sum pays for the exact test.
        if not torch.isfinite(tokens.sum()) and not torch.isfinite(tokens).all():
            raise ValueError("tokens contain NaN or inf")
        for name in sorted(self.required_signals(ctx.training)):
            value = getattr(ctx, name)
            if value is None:
                raise ValueError(
                    f"reducer {self.id!r} needs the ctx signal {name!r}, which is missing "
                    f"(set Context.{name})"
                )
            if isinstance(value, Tensor) and value.shape[0] != b:
                raise ValueError(
                    f"ctx.{name} has batch size {value.shape[0]}, tokens have {b}"
                )
        if ctx.generator is not None and not isinstance(ctx.generator, torch.Generator):
            raise ValueError(f"ctx.generator must be a torch.Generator, got {type(ctx.generator).__name__}")
        if ctx.attn_received is not None and "attn_received" in self.signals:
            if tuple(ctx.attn_received.shape) != (b, tn):
                raise ValueError(
                    f"ctx.attn_received must be [B, T*N] = {(b, tn)}, got {tuple(ctx.attn_received.shape)}"
                )
        if ctx.keys is not None and "keys" in self.signals:
            if ctx.keys.dim() != 3 or tuple(ctx.keys.shape[:2]) != (b, tn):
                raise ValueError(
                    f"ctx.keys must be [B, T*N, Dk] with B, T*N = {(b, tn)}, got {tuple(ctx.keys.shape)}"
                )
        self.check_geometry(ctx, d)

    def check_geometry(self, ctx: Context, d: int) -> None:
        """Learned reducers sized at construction check the runtime geometry here."""
        if self.learned and d != self.dim:
            raise ValueError(f"reducer {self.id!r} was built for D={self.dim}, tokens have D={d}")

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def extra_repr(self) -> str:
        return f"id={self.id!r}, budget={self.budget}"
