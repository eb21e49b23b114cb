"""The one optimisation loop every stage uses: AdamW, linear warm-up then cosine decay, gradient clipping.

Batches are drawn with a torch.Generator seeded by the recipe seed, so two runs of a stage with the same
recipe see the same batches in the same order (and every reducer in stage 3 sees the same batches).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .recipe import OptimRecipe


@dataclass
class FitReport:
    steps: int
    seconds: float
    loss_first: float  # mean over the first 10% of steps
    loss_last: float  # mean over the last 10% of steps

    def to_dict(self) -> dict:
        return {
            "steps": self.steps,
            "seconds": round(self.seconds, 2),
            "loss_first": self.loss_first,
            "loss_last": self.loss_last,
        }


def lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / max(1, warmup)
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def batches(
    n: int, batch: int, steps: int, seed: int, weights: Tensor | None = None
) -> Iterable[Tensor]:
    """`steps` index batches over range(n), seeded: shuffled epochs, or with `weights` [n] each batch
    drawn with replacement in proportion to them (tokenbench.train.balance)."""
    if n < 1:
        raise ValueError("no training samples")
    g = torch.Generator().manual_seed(seed)
    if weights is not None:
        if tuple(weights.shape) != (n,) or not torch.isfinite(weights).all() or (weights < 0).any():
            raise ValueError(f"weights must be [{n}] finite and non-negative, got {tuple(weights.shape)}")
        for _ in range(steps):
            yield torch.multinomial(weights, batch, replacement=True, generator=g)
        return
    perm, pos = torch.randperm(n, generator=g), 0
    for _ in range(steps):
        if pos + batch > n:
            perm, pos = torch.randperm(n, generator=g), 0
        yield perm[pos : pos + min(batch, n)]
        pos += batch


def fit(
    params: list[nn.Parameter],
    loss_fn: Callable[[Tensor, int], Tensor],
    n_samples: int,
    recipe: OptimRecipe,
    seed: int,
    desc: str,
    progress: bool = True,
    weights: Tensor | None = None,
) -> FitReport:
    """Minimise loss_fn(batch_indices, step) over `recipe.steps` steps (batches drawn by `weights`, if
    given, see `batches`)."""
    from tqdm import tqdm

    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError(f"{desc}: nothing to train (no parameter requires grad)")
    opt = torch.optim.AdamW(params, lr=recipe.lr, weight_decay=recipe.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, recipe.steps, recipe.warmup))
    losses: list[float] = []
    start = time.perf_counter()
    bar = tqdm(
        batches(n_samples, recipe.batch, recipe.steps, seed, weights),
        total=recipe.steps,
        desc=desc,
        disable=not progress,
        leave=False,
    )
    for step, idx in enumerate(bar):
        loss = loss_fn(idx, step)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{desc}: loss became {loss.item()} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, recipe.clip)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 10 == 0:
            bar.set_postfix(loss=f"{losses[-1]:.3f}")
    k = max(1, len(losses) // 10)
    return FitReport(
        steps=len(losses),
        seconds=time.perf_counter() - start,
        loss_first=float(sum(losses[:k]) / k),
        loss_last=float(sum(losses[-k:]) / k),
    )
