"""How much does a trained model's planned speed follow its speed input? An open-loop probe.

Behaviour-cloned driving models that are given the ego speed can learn to copy it ("inertia",
Codevilla et al., ICCV 2019, "Exploring the limitations of behavior cloning for autonomous driving"):
the planned speed tracks the measured one instead of the scene, so the car holds its speed behind a
slower leader. Our encoder adds a speed embedding to every token (LMDrive's velocity embedding), so
the question applies. For recorded samples this prints, per group of samples, the mean of

    v        the speed input (m/s, the newest frame's)
    expert   the expert's planned speed: its last waypoint's forward distance / horizon (m/s)
    model    the model's planned speed, the same way, from the recorded sensors
    slope    d(model's planned speed) / d(speed input): the model re-run with every frame of the window
             encoded with speed + delta and speed - delta, (plan(+) - plan(-)) / (2 delta)

Groups: "slowing" (the expert plans at least `--margin` m/s below v: braking behind a slower car, or
before a turn), "steady" (within 1 m/s), "speeding up" (at least `--margin` above v), and all samples.
A model that reads the scene matches the expert on "slowing"; one that copies its input plans near v
there, and its slope is near 1 (the expert's plan depends on the scene, not on a speed input).

    python scripts/probe_speed_reliance.py --data DIR [--split heldout|train|dagger2] [--delta 3]

DIR is the data folder of `tokenbench train --profile default --data DIR` (encoder features are taken
from its cache for the recorded pass; the shifted passes re-encode the window's frames).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from tokenbench.model.encoder import FrameTokens
from tokenbench.profiles import get_profile
from tokenbench.sim.spec import WAYPOINT_DT, WAYPOINTS
from tokenbench.train import weights_dir
from tokenbench.train.loading import load_weights
from tokenbench.train.trainer import Trainer, with_reducer
from tokenbench.train.weights_dirs import default_data_dir

HORIZON_S = WAYPOINTS * WAYPOINT_DT


def planned_speed(waypoints: torch.Tensor) -> torch.Tensor:
    """waypoints [B, 10, 2] (ego frame, x forward) -> mean planned speed over the horizon [B], m/s."""
    return waypoints[:, -1, 0] / HORIZON_S


@torch.inference_mode()
def encode_window(encoder, store, frame_index: torch.Tensor, speed_shift: float) -> FrameTokens:
    """Re-encode the T frames of each sample with every speed shifted -> FrameTokens [B, T*N, ...]."""
    b, t = frame_index.shape
    flat = frame_index.reshape(-1)
    out = encoder(store.rgb[flat], store.bev[flat], (store.speed[flat].float() + speed_shift).clamp(min=0))
    return FrameTokens(
        tokens=out.tokens.reshape(b, t * out.tokens.shape[1], -1),
        attn_received=out.attn_received.reshape(b, -1),
        keys=out.keys.reshape(b, t * out.keys.shape[1], -1),
    )


@torch.inference_mode()
def probe(model, store, samples, bank, delta: float, batch: int = 64) -> dict[str, torch.Tensor]:
    """Per sample: v, expert, model, model_plus, model_minus (planned speeds, m/s)."""
    cols: dict[str, list[torch.Tensor]] = {k: [] for k in ("v", "expert", "model", "plus", "minus")}
    for s in range(0, len(samples), batch):
        idx = torch.arange(s, min(s + batch, len(samples)))
        fi = samples.frame_index[idx]
        ids, mask = samples.text_ids[idx], samples.text_mask[idx]
        cols["v"].append(store.speed[fi[:, -1]].float())
        cols["expert"].append(planned_speed(samples.target[idx]))
        cols["model"].append(planned_speed(model.forward_tokens(bank.window(fi), ids, mask)))
        for name, shift in (("plus", delta), ("minus", -delta)):
            frames = encode_window(model.encoder, store, fi, shift)
            cols[name].append(planned_speed(model.forward_tokens(frames, ids, mask)))
    return {k: torch.cat(v) for k, v in cols.items()}


def summarise(r: dict[str, torch.Tensor], delta: float, margin: float) -> list[tuple[str, int, list[float]]]:
    """Rows (group, samples, [v, expert, model, slope]) for the groups of the module docstring."""
    gap = r["expert"] - r["v"]
    # the minus pass clamps speeds at 0: the slope is read over the shift actually applied
    applied = delta + torch.minimum(r["v"], torch.tensor(delta))
    slope = (r["plus"] - r["minus"]) / applied
    groups = {
        "slowing": gap <= -margin,
        "steady": gap.abs() < 1.0,
        "speeding up": gap >= margin,
        "all": torch.ones_like(gap, dtype=torch.bool),
    }
    rows = []
    for name, sel in groups.items():
        if sel.any():
            vals = [float(r["v"][sel].mean()), float(r["expert"][sel].mean()), float(r["model"][sel].mean()),
                    float(slope[sel].mean())]
            rows.append((name, int(sel.sum()), vals))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, default=None, help="weights directory (default: shipped)")
    ap.add_argument("--data", type=Path, default=None, help="episode directory (default: the profile's)")
    ap.add_argument("--reducer", default="all")
    ap.add_argument("--budget", type=int, default=None)
    ap.add_argument("--split", default="heldout", help="heldout | train | dagger<r> (default heldout)")
    ap.add_argument("--delta", type=float, default=3.0, help="speed shift in m/s (default 3)")
    ap.add_argument("--margin", type=float, default=2.0, help="slowing / speeding-up threshold, m/s")
    ap.add_argument("--max-samples", type=int, default=2000, help="evenly spaced subset (default 2000)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.delta <= 0:
        raise SystemExit("--delta must be positive")
    torch.set_num_threads(args.threads)
    prof = get_profile(args.profile)
    root = args.weights or weights_dir(prof.name)
    trainer = Trainer(prof, root, args.data or default_data_dir(prof.name), None, "base", progress=True)
    trainer.encoder()
    model = with_reducer(trainer.base, args.reducer, args.budget or prof.budget, trainer.recipe.seed)
    model = load_weights(model, root).eval()
    samples, bank, store = trainer.samples(args.split), trainer.bank(args.split), trainer.store(args.split)
    if len(samples) > args.max_samples:
        samples = samples.subset(torch.linspace(0, len(samples) - 1, args.max_samples).long())
    rows = summarise(probe(model, store, samples, bank, args.delta), args.delta, args.margin)
    print(f"{args.reducer} ({root}), {args.split}: {len(samples)} samples, speed shift +-{args.delta} m/s")
    print("planned speed = last waypoint's forward distance / 2.5 s; slope = d(model plan) / d(speed input)")
    print(f"{'group':12s} {'samples':>7s} {'v':>6s} {'expert':>7s} {'model':>7s} {'slope':>6s}")
    for name, n, (v, e, m, s) in rows:
        print(f"{name:12s} {n:7d} {v:6.2f} {e:7.2f} {m:7.2f} {s:6.2f}")


if __name__ == "__main__":
    main()
