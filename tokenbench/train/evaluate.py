"""Open-loop waypoint errors on held-out episodes (written next to every trained checkpoint as JSON).

l1   mean absolute error over all coordinates (the training loss), metres
ade  average displacement error: mean over the 10 waypoints of the L2 distance, metres
fde  final displacement error: L2 distance at the last (2.5 s) waypoint, metres
"""

from __future__ import annotations

import torch

from tokenbench.model.mllm import DrivingMLLM

from .data import FeatureBank, SampleSet
from .objective import step_generator


@torch.inference_mode()
def open_loop_errors(
    model: DrivingMLLM, bank: FeatureBank, samples: SampleSet, batch: int = 32, seed: int = 0
) -> dict:
    model.eval()
    l1 = ade = fde = 0.0
    for i, s in enumerate(range(0, len(samples), batch)):
        idx = torch.arange(s, min(s + batch, len(samples)))
        wp = model.forward_tokens(
            bank.window(samples.frame_index[idx]),
            samples.text_ids[idx],
            samples.text_mask[idx],
            generator=step_generator(seed, i),
        )
        err = wp - samples.target[idx]
        dist = err.norm(dim=-1)  # [B, 10]
        l1 += float(err.abs().mean(dim=(1, 2)).sum())
        ade += float(dist.mean(dim=1).sum())
        fde += float(dist[:, -1].sum())
    n = len(samples)
    return {"samples": n, "l1": round(l1 / n, 4), "ade": round(ade / n, 4), "fde": round(fde / n, 4)}
