"""The driving objective shared by stages 2 and 3 (SToRM §III-E): L = L_wp + sum(ctx.aux_losses).

L_wp is the l1 distance between predicted and expert waypoints [B, 10, 2] (metres). Reducers that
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


def driving_loss(
    model: DrivingMLLM,
    bank: FeatureBank,
    samples: SampleSet,
    idx: Tensor,
    step: int,
    seed: int,
    labels: Tensor | None = None,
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
    loss = F.l1_loss(wp, samples.target[idx])
    for aux in inputs.ctx.aux_losses.values():
        loss = loss + aux
    return loss
