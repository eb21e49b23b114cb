"""The driving objective shared by stages 2 and 3 (SToRM §III-E): L = L_wp + sum(ctx.aux_losses).

L_wp is the l1 distance between predicted and expert waypoints [B, 10, 2] (metres; x forward, y left).
`lateral_weight` w weights the lateral component, L_wp = mean(|dx| + w |dy|) / 2 (w = 1: the plain l1
mean, the recipe's default); a pilot's lever (docs/model.md "Recipe history"), since the closed loop
loses more to the model's path than to its speed (reports/split-control). Reducers that
train an auxiliary objective put it, already weighted, into `ctx.aux_losses` (SToRM: lambda * L_score
with lambda = 50, l1 against the pseudo-labels); the harness only adds their sum, so no method is
special-cased here. Stochastic reducers get a torch.Generator seeded by (seed, step).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from tokenbench.model.mllm import DrivingMLLM

from .data import FeatureBank, SampleSet


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) % (2**63 - 1))


def waypoint_l1(pred: Tensor, target: Tensor, lateral_weight: float = 1.0) -> Tensor:
    """mean(|dx| + w |dy|) / 2 over [..., 2] waypoints; w = 1 is F.l1_loss exactly."""
    if lateral_weight == 1.0:
        return F.l1_loss(pred, target)
    if lateral_weight < 0:
        raise ValueError(f"lateral_weight must be >= 0, got {lateral_weight}")
    err = (pred - target).abs()
    return (err[..., 0] + lateral_weight * err[..., 1]).mean() / 2


def driving_loss(
    model: DrivingMLLM,
    bank: FeatureBank,
    samples: SampleSet,
    idx: Tensor,
    step: int,
    seed: int,
    labels: Tensor | None = None,
    lateral_weight: float = 1.0,
) -> Tensor:
    frames = bank.window(samples.frame_index[idx])
    pseudo = labels[idx].float() if labels is not None else None
    wp, inputs = model.forward_tokens(
        frames,
        samples.text_ids[idx],
        samples.text_mask[idx],
        generator=step_generator(seed, step),
        pseudo_labels=pseudo,
        return_inputs=True,
    )
    loss = waypoint_l1(wp, samples.target[idx], lateral_weight)
    for aux in inputs.ctx.aux_losses.values():
        loss = loss + aux
    return loss
