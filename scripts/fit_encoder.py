"""Stage 1 alone, with its length or seed changed: an encoder for probes, never a suite checkpoint.

The pipeline's stage 1 (tokenbench/train/encoder_stage.py: BEV occupancy + waypoints, then frozen) on the
recipe's stage-0 expert episodes and training / held-out split, with `--steps` and `--seed` replacing
the recipe's encoder steps and seed (the seed also draws the encoder's initial weights, as
`build_mllm(seed=...)` does in the pipeline). Everything else is the recipe's. The checkpoint's config
hash is the pipeline's encoder hash of that recipe, so no later stage of the suite mistakes it for its
own encoder (a different length or seed gives another hash).

    python scripts/fit_encoder.py --data DATA --out FILE.safetensors [--steps 1600] [--seed 1]

DATA is a stage-0 data folder (`tokenbench train --data DATA`; collected there if empty, as the
pipeline does). Writes FILE (safetensors, float32) and FILE's .json (the fit, and the held-out errors of
the pretraining heads, per BEV channel too); a finished FILE is never overwritten. Feed FILE to
`scripts/probe_vehicle_tokens.py --encoder FILE`.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.profiles import Profile, get_profile  # noqa: E402
from tokenbench.train.checkpoints import prefixed, save_checkpoint  # noqa: E402
from tokenbench.train.encoder_stage import pretrain_errors, train_encoder  # noqa: E402
from tokenbench.train.recipe import Recipe, with_overrides  # noqa: E402
from tokenbench.train.trainer import Trainer, write_report  # noqa: E402


def encoder_profile(profile_name: str, steps: int | None, seed: int | None) -> Profile:
    """The profile with stage 1's steps and the seed replaced in its recipe (None keeps the recipe's)."""
    overrides: dict = {}
    if steps is not None:
        if steps < 1:
            raise SystemExit(f"--steps must be >= 1, not {steps}")
        overrides["encoder"] = {"steps": steps}
    if seed is not None:
        overrides["seed"] = seed
    return with_overrides(get_profile(profile_name), overrides)


def encoder_recipe(profile_name: str, steps: int | None, seed: int | None) -> Recipe:
    """The recipe `encoder_profile` trains under."""
    return Recipe.for_profile(encoder_profile(profile_name, steps, seed))


def fit_encoder(data: Path, out: Path, profile_name: str = "default", steps: int | None = None,
                seed: int | None = None, threads: int = 0, progress: bool = True) -> dict:
    """Fit stage 1 under the changed recipe into `out`; returns the report written beside it."""
    out = Path(out)
    if out.suffix != ".safetensors":
        raise SystemExit(f"--out must name a .safetensors file, not {out}")
    if out.exists():
        raise SystemExit(f"{out} exists: a finished checkpoint is never overwritten")
    if threads:
        torch.set_num_threads(threads)
    # the pipeline's own trainer (its data, split and initial weights: build_mllm with the recipe's
    # seed), whose stage 1 is fitted here with the heads kept for the per-channel errors
    trainer = Trainer(encoder_profile(profile_name, steps, seed), out.parent, data, None, "base", progress)
    recipe = trainer.recipe
    train_store, held_store = trainer.stores()
    print(f"stage 1 ({recipe.encoder.steps} steps, seed {recipe.seed}) on {len(train_store)} frames; "
          f"held out {len(held_store)}", flush=True)
    fit, heads = train_encoder(trainer.base.encoder, train_store, recipe, progress)
    errors = pretrain_errors(trainer.base.encoder, heads, held_store)
    _, chash = trainer.encoder_ckpt()  # the pipeline's encoder hash of this recipe
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, prefixed(trainer.base.encoder, "encoder"),
                    {**trainer.meta("encoder", chash), "script": "scripts/fit_encoder.py"})
    report = {"config_hash": chash, "data": str(data), "steps": recipe.encoder.steps, "seed": recipe.seed,
              "training_frames": len(train_store), "fit": fit.to_dict(), "heldout": errors}
    write_report(out, report)
    return report


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a stage-0 data folder")
    ap.add_argument("--out", type=Path, required=True, help="the encoder checkpoint to write (.safetensors)")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--steps", type=int, default=None, help="stage-1 steps (default: the recipe's)")
    ap.add_argument("--seed", type=int, default=None, help="seed (default: the recipe's)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    report = fit_encoder(args.data, args.out, args.profile, args.steps, args.seed, args.threads,
                         not args.no_progress)
    print(report)


if __name__ == "__main__":
    main()
