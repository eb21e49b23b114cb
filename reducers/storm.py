"""SToRM: supervised token reduction for driving MLLMs (paper /work/shared/paper/storm.tex, §III-B..E).

    tokens  [B, T*N, D]  frame-major
    Z~      [B, T*N, D]  = LayerNorm(tokens)                         eq. 1 (shared by predictor and ACM)
    s       [B, T*N]     = predictor(Z~)                             eqs. 2-8 (storm_predictor.py)
    output  [B, budget, D]: per frame tau, the K_tau anchors (top-K_tau of s_tau) of Z~_tau, each plus the
            merge of the context tokens assigned to it                eqs. 9-11 (storm_acm.py)

K_tau = frame_budgets(budget, T) (budget // T per frame, the remainder to the most recent frames; the
paper's geometry T=30, budget 120 gives K=4). Output is frame-major, anchors in ascending token order
within a frame. Training (ctx.training): `ctx.aux_losses["score"] = score_weight * l1(s, pseudo_labels)`
(lambda = 50, plain mean absolute error over the visual tokens, no normalisation of either side: the paper
gives none); Gumbel noise for the hard assignment comes from `ctx.generator`. The top-K selection is not
differentiable, so the predictor (mixer blocks, W5) learns from the score loss only; the eq.-1 LayerNorm
is read by both paths and learns from both; the ACM projections learn through the output.

Registered variants (paper Tables IV and V), each a `StormVariant` on the same class:

    id                           predictor     window   merge
    storm                        MLP-Mixer     yes      hard (Gumbel + straight-through)
    storm-anchors                MLP-Mixer     yes      none (top-K anchors only)
    storm-soft                   MLP-Mixer     yes      soft (softmax weights: all context into all anchors)
    storm-nowindow               MLP-Mixer     no       hard
    storm-transformer            Transformer   yes      hard
    storm-transformer-nowindow   Transformer   no       hard

`score_scale` multiplies the predictor's output, s = score_scale * W5 U: the same function class and the
same top-K (a positive constant never changes a ranking), a different conditioning of the score fit.
The default, None, is 1/(T*N): the scores in units of the uniform label. AdamW's steps are fixed in
parameter units, so with eq. 8 literally (score_scale = 1.0, how every SToRM checkpoint before session
29 was trained) the scores move by about the learning rate per step while sum-1 pseudo-labels over T*N
tokens are about 1/(T*N) and differ between tokens by less; at the default profile's 150 stage-3 steps
the predictor then fitted its labels at chance (held-out per-frame top-K overlap 0.26 against chance
0.20), and at 1/(T*N) it fits them (0.51): reports/probe-storm-selection/. An optimisation choice where
the paper is silent, taken on the method's own objective (the predictor must imitate its labels), not
on driving; `training_key` puts it in the checkpoint hash.

Deviations and choices (see also the two part modules): parameters are sized for the construction geometry
(frames, tokens_per_frame, dim), so any other runtime T, N or D is a ValueError; the output tokens live in
the eq.-1 normalised space (the ACM is defined on Z~), not the raw encoder space; no biases in the
equations' matrices; Gumbel temperature 1.0 (hparam `temperature`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from .api import Context, Reducer, frame_budgets
from .registry import register
from .storm_acm import AnchorContextMerge, AnchorSplit, acm_macs, gather_tokens, split_anchors
from .storm_predictor import ImportancePredictor, PredictorConfig, PredictorKind, predictor_macs


@dataclass(frozen=True)
class StormVariant:
    predictor: PredictorKind = "mixer"
    window: bool = True
    merge: Literal["hard", "soft", "none"] = "hard"


def score_loss(scores: Tensor, pseudo_labels: Tensor, weight: float) -> Tensor:
    """lambda * l1(s, pseudo labels): mean absolute error over [B, T*N], computed in float32."""
    return weight * (scores.float() - pseudo_labels.float()).abs().mean()


def source_map(split: AnchorSplit, weights: Tensor | None, N: int) -> Tensor:
    """[B, T, K_max, T*N]: 1 at each anchor's own token, plus its (detached) assignment weights."""
    b, t, k = split.anchor_index.shape
    offsets = (torch.arange(t, device=split.anchor_index.device) * N)[None, :, None]
    out = torch.zeros(b, t, k, t * N, device=split.anchor_index.device)
    out.scatter_(-1, (split.anchor_index + offsets)[..., None], 1.0)
    if weights is not None:
        context = (split.context_index + offsets)[:, :, None, :].expand(b, t, k, -1)
        out.scatter_add_(-1, context, weights.detach().float())
    return out


class SToRM(Reducer):
    """Importance predictor + anchor-context merging. See the module docstring."""

    learned = True
    variant: ClassVar[StormVariant] = StormVariant()
    train_signals = frozenset({"pseudo_labels", "generator"})

    def __init__(
        self,
        budget: int = 120,
        *,
        depth: int = 4,
        radius: int = 1,
        dilation: int = 2,
        head_dim: int = 64,
        temperature: float = 1.0,
        score_weight: float = 50.0,
        score_scale: float | None = None,
        transformer_head_dim: int = 64,
        transformer_ffn_ratio: int = 2,
        **geometry: Any,
    ) -> None:
        super().__init__(budget, **geometry)  # dim, frames, tokens_per_frame, text_dim, key_dim
        dim, frames, tokens_per_frame = self.dim, self.frames, self.tokens_per_frame
        if score_weight < 0:
            raise ValueError(f"score_weight (lambda) must be >= 0, got {score_weight}")
        if score_scale is None:
            score_scale = 1.0 / (frames * tokens_per_frame)  # the uniform label's value
        if not score_scale > 0:
            raise ValueError(f"score_scale must be > 0, got {score_scale}")
        v = self.variant
        self.score_weight, self.score_scale = float(score_weight), float(score_scale)
        self.input_norm = nn.LayerNorm(dim)  # eq. 1
        self.predictor = ImportancePredictor(PredictorConfig(
            frames, tokens_per_frame, dim, kind=v.predictor, window=v.window, depth=depth, radius=radius,
            dilation=dilation, head_dim=transformer_head_dim, ffn_ratio=transformer_ffn_ratio,
        ))
        self.acm: AnchorContextMerge | None = None
        if v.merge != "none":
            self.acm = AnchorContextMerge(dim, head_dim=head_dim, mode=v.merge, temperature=temperature)

    def training_key(self) -> dict[str, Any]:
        # 1.0 (eq. 8 literally) is left out, so that checkpoints trained before the option keep their hashes
        return {} if self.score_scale == 1.0 else {"score_scale": self.score_scale}

    def check_geometry(self, ctx: Context, d: int) -> None:
        if (ctx.T, ctx.N, d) != (self.frames, self.tokens_per_frame, self.dim):
            raise ValueError(
                f"reducer {self.id!r} was built for T={self.frames}, N={self.tokens_per_frame}, "
                f"D={self.dim}; got T={ctx.T}, N={ctx.N}, D={d}"
            )
        if ctx.training and ctx.pseudo_labels is not None:
            expected = (ctx.pseudo_labels.shape[0], ctx.T * ctx.N)
            if tuple(ctx.pseudo_labels.shape) != expected:
                raise ValueError(
                    f"ctx.pseudo_labels must be [B, T*N] = {expected}, got {tuple(ctx.pseudo_labels.shape)}"
                )
            if not torch.isfinite(ctx.pseudo_labels).all():
                raise ValueError("ctx.pseudo_labels contain NaN or inf")

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        b, _, d = tokens.shape
        t, n = ctx.T, ctx.N
        z = self.input_norm(tokens)
        scores = self.predictor(z)
        if self.score_scale != 1.0:
            scores = scores * self.score_scale
        # a sort of NaN scores is silently arbitrary (each frame's first tokens): refuse it instead
        if not torch.isfinite(scores).all():
            raise ValueError(f"reducer {self.id!r}: the importance predictor's scores contain NaN or inf "
                             "(its weights or inputs are broken)")
        ctx.scores = scores
        if ctx.training:
            ctx.aux_losses["score"] = score_loss(scores, ctx.pseudo_labels, self.score_weight)
        split = split_anchors(scores.detach().reshape(b, t, n), frame_budgets(self.budget, t))
        zf = z.reshape(b, t, n, d)
        weights = None
        if self.acm is None:
            merged = gather_tokens(zf, split.anchor_index)
        else:
            use_noise = ctx.training and self.variant.merge == "hard"
            merged, weights = self.acm(zf, split, ctx.generator if use_noise else None)
        valid = split.anchor_valid
        offsets = (torch.arange(t, device=tokens.device) * n)[None, :, None]
        ctx.source_index = (split.anchor_index + offsets)[:, valid]
        ctx.source_map = source_map(split, weights, n)[:, valid]
        return merged[:, valid]

    def importance_predictor_macs(self, T: int, N: int, D: int) -> int:
        """The importance predictor's MACs alone (eqs. 2-8), batch 1: what Table VI's scaling is about."""
        v, cfg = self.variant, self.predictor.cfg
        return predictor_macs(v.predictor, v.window, T, N, D, depth=cfg.depth, radius=cfg.radius,
                              ffn_ratio=cfg.ffn_ratio)

    def macs(self, T: int, N: int, D: int) -> int:
        """Predictor + ACM multiply-accumulates of one call, batch 1 (norms, elementwise ops not counted)."""
        total = self.importance_predictor_macs(T, N, D)
        if self.acm is not None:
            total += acm_macs(T, N, D, self.acm.head_dim, frame_budgets(self.budget, T))
        return total


@register("storm")
class Storm(SToRM):
    variant = StormVariant("mixer", True, "hard")


@register("storm-anchors")
class StormAnchors(SToRM):
    variant = StormVariant("mixer", True, "none")
    train_signals = frozenset({"pseudo_labels"})


@register("storm-soft")
class StormSoft(SToRM):
    variant = StormVariant("mixer", True, "soft")
    train_signals = frozenset({"pseudo_labels"})


@register("storm-nowindow")
class StormNoWindow(SToRM):
    variant = StormVariant("mixer", False, "hard")


@register("storm-transformer")
class StormTransformer(SToRM):
    variant = StormVariant("transformer", True, "hard")


@register("storm-transformer-nowindow")
class StormTransformerNoWindow(SToRM):
    variant = StormVariant("transformer", False, "hard")
