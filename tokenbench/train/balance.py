"""Sampling weights that balance the training samples over instruction kinds.

The recorded episodes are dominated by "follow the road / lane" (about 45 % of the expert's samples);
the maneuvers the instruction decides (turn left / right, a roundabout exit, a lane change) are 3-6 %
each, and the frames where the expert actually turns are about a third of those. Behaviour cloning
with uniform batches learned to ignore a turn's direction: on its own training samples where the
expert turns, the all-token model kept going straight, and swapping "left" and "right" in the text did
not change its output (docs/model.md "Recipe history"). Fine-tuned on batches with more turn samples
it learned the turns within a few hundred steps, so the samples are there; their share was too small.

`sample_weights(kinds, how)`:

    "kind"  weight 1 / count(kind): every instruction kind is drawn equally often (command-balanced
            batches, as conditional imitation learning balances its high-level commands; Codevilla et
            al., ICRA 2018);
    "sqrt"  weight 1 / sqrt(count(kind)): square-root sampling, halfway between uniform and balanced
            (Mahajan et al., ECCV 2018);
    "none"  None: uniform shuffled epochs.

The weights depend on the instruction kind of a sample only (what the model is told), never on a
reducer, so every reducer's stage 3 draws from the same distribution.

    kinds  list[str] of length S (SampleSet.kinds; "" = unknown, a kind of its own)
    ->     float64 weights [S] summing to 1, or None
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import torch
from torch import Tensor

BALANCE_CHOICES = ("none", "sqrt", "kind")
_POWER = {"sqrt": 0.5, "kind": 1.0}


def sample_weights(kinds: Sequence[str], how: str) -> Tensor | None:
    if how not in BALANCE_CHOICES:
        raise ValueError(f"unknown sample balancing {how!r} (choose from {', '.join(BALANCE_CHOICES)})")
    if how == "none":
        return None
    if not kinds:
        raise ValueError("no samples to weight")
    count = Counter(kinds)
    w = torch.tensor([count[k] ** -_POWER[how] for k in kinds], dtype=torch.float64)
    return w / w.sum()
