"""Does a model follow the instruction's direction? An open-loop probe on recorded samples.

For every sample of a sided instruction kind (turn / change lane, left / right) where the expert's last
waypoint is more than `lateral` metres to the side (the expert is executing the maneuver), the mean
lateral offset of the last waypoint (y10, metres, + = left): the expert's, the model's, and the model's
with "left" and "right" swapped in the text. A model that reads the instruction follows the expert and
moves toward the other side when the words are swapped; one that ignores it gives the same number
twice. Kinds in `unthresholded` (e.g. go_straight, whose y10 is near 0) take every sample.

Used by scripts/probe_instruction_following.py and scripts/pilot_maneuver_variants.py.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .data import FeatureBank, SampleSet

SIDED = ("turn_left", "turn_right", "change_lane_left", "change_lane_right")


def swap_sides(text: str) -> str:
    """The instruction with "left" and "right" exchanged."""
    return text.replace("left", "\0").replace("right", "left").replace("\0", "right")


def instruction_probe(model, samples: SampleSet, bank: FeatureBank, text_tokens: int, lateral: float = 4.0,
                      kinds: Sequence[str] = SIDED, unthresholded: Sequence[str] = ()) -> dict[str, dict]:
    """kind -> {samples, expert, model, swapped} (mean y10, metres); kinds without samples are left out."""
    y10 = samples.target[:, -1, 1]
    out = {}
    with torch.inference_mode():
        for kind in kinds:
            rows = [i for i, k in enumerate(samples.kinds) if k == kind
                    and (kind in unthresholded or abs(float(y10[i])) > lateral)]
            if not rows:
                continue
            idx = torch.tensor(rows)
            frames = bank.window(samples.frame_index[idx])
            pred = model.forward_tokens(frames, samples.text_ids[idx], samples.text_mask[idx])[:, -1, 1]
            texts = [swap_sides(samples.instructions[i]) for i in rows]
            ids, mask = model.tokenizer.encode(texts, text_tokens)
            swapped = model.forward_tokens(frames, ids, mask)[:, -1, 1]
            out[kind] = {"samples": len(rows), "expert": round(float(y10[idx].mean()), 2),
                         "model": round(float(pred.mean()), 2), "swapped": round(float(swapped.mean()), 2)}
    return out
