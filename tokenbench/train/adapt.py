"""Stage 3: adapt one reducer with encoder and LLM frozen — the same recipe for every reducer.

Trained: the projector and waypoint head (initialised from the all-token model) and the reducer's own
parameters (if `reducer.learned`). Loss: l1 waypoints + sum(ctx.aux_losses); reducers whose
`train_signals` include `pseudo_labels` (the SToRM family) get the cached pseudo-labels. Same data,
steps, batch, learning rate and seed for every reducer: only the reduction module differs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from tokenbench.model.mllm import DrivingMLLM

from .balance import sample_weights
from .data import FeatureBank, SampleSet
from .loop import FitReport, fit
from .objective import driving_loss
from .recipe import Recipe
from .threads import torch_threads

# torch threads of every stage-3 fit, wherever it runs (the pipeline's workers or its own process, a
# pilot script): other thread counts sum in another order, and SToRM's hard Gumbel argmax turns those
# last-bit differences into other weights (session 29: storm @ 120 open-loop l1 1.392 at 2 threads
# against 1.512 at 1), so the thread count would change what stage 3 produces
STAGE3_THREADS = 1


def adapt_reducer(
    model: DrivingMLLM,
    bank: FeatureBank,
    samples: SampleSet,
    recipe: Recipe,
    labels: Tensor | None = None,
    progress: bool = True,
) -> FitReport:
    red = model.reducer
    needs = "pseudo_labels" in red.required_signals(training=True)
    if needs and labels is None:
        raise ValueError(f"reducer {red.id!r} trains on pseudo_labels, none were given")
    torch.manual_seed(recipe.seed)
    for p in red.parameters():
        p.requires_grad_(True)
    params = list(model.projector.parameters()) + list(model.head.parameters()) + list(red.parameters())
    model.projector.train()
    model.head.train()
    red.train()
    try:
        with torch_threads(STAGE3_THREADS):
            return fit(
                params,
                lambda idx, step: driving_loss(
                    model, bank, samples, idx, step, recipe.seed, labels if needs else None,
                    lateral_weight=recipe.lateral_weight,
                ),
                len(samples),
                recipe.adapt,
                recipe.seed,
                f"stage 3: {red.id}@{red.budget}",
                progress,
                weights=sample_weights(samples.kinds, recipe.balance),
            )
    finally:
        model.eval()
        for p in red.parameters():
            p.requires_grad_(False)
