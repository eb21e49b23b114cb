"""Does a trained model follow the instruction's direction? An open-loop probe on recorded samples.

For every sample whose instruction kind names a side (turn / change lane, left / right) and where the
expert's last waypoint is more than `--lateral` metres to the side (the expert is executing the
maneuver), print the mean lateral offset of the last waypoint (y10, metres, + = left): the expert's,
the model's, and the model's with "left" and "right" swapped in the text. A model that reads the
instruction follows the expert and moves toward the other side when the words are swapped; one that
ignores it gives the same number twice.

    python scripts/probe_instruction_following.py [--weights DIR] [--reducer all] [--split train|heldout]
    python scripts/probe_instruction_following.py --checkpoint OLD/all-token.safetensors   # any stage-2
        checkpoint of the profile, read under the hash it records (e.g. one from an older recipe:
        `git show REV:tokenbench/assets/weights/default/proxy/all-token.safetensors > OLD.safetensors`)

The samples are those `tokenbench train` builds (expert episodes of the profile's data directory,
encoder features from its cache; encoded here if missing).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from tokenbench.profiles import get_profile
from tokenbench.train import weights_dir
from tokenbench.train.checkpoints import read_meta
from tokenbench.train.instruction_probe import SIDED, instruction_probe
from tokenbench.train.loading import load_weights
from tokenbench.train.trainer import Trainer, with_reducer
from tokenbench.train.weights_dirs import default_data_dir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, default=None, help="weights directory (default: shipped)")
    ap.add_argument("--data", type=Path, default=None, help="episode directory (default: the profile's)")
    ap.add_argument("--reducer", default="all")
    ap.add_argument("--budget", type=int, default=None)
    ap.add_argument("--split", default="train", choices=("train", "heldout"))
    ap.add_argument("--lateral", type=float, default=4.0, help="|y10| threshold in metres (default 4)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="a stage-2 (all-token) checkpoint to probe instead, read under its own hash")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    prof = get_profile(args.profile)
    root = args.weights or weights_dir(prof.name)
    trainer = Trainer(prof, root, args.data or default_data_dir(prof.name), None, "base", progress=True)
    trainer.encoder()
    budget = args.budget or prof.budget
    if args.checkpoint:
        trainer.load_base(args.checkpoint, read_meta(args.checkpoint)["config_hash"])
        model, root = trainer.base.eval(), args.checkpoint
    else:
        model = with_reducer(trainer.base, args.reducer, budget, trainer.recipe.seed)
        model = load_weights(model, root).eval()
    samples, bank = trainer.samples(args.split), trainer.bank(args.split)
    rows = instruction_probe(model, samples, bank, prof.text_tokens, args.lateral)
    if not rows:
        raise SystemExit(f"no {args.split} samples of the kinds {SIDED} with |y10| > {args.lateral} m")
    print(f"{args.reducer} ({root}), {args.split} samples with |y10| > {args.lateral} m")
    print("y10 = lateral offset of the last waypoint, metres, + = left")
    print(f"{'kind':20s} {'samples':>7s} {'expert':>7s} {'model':>7s} {'swapped':>8s}")
    for kind, r in rows.items():
        print(f"{kind:20s} {r['samples']:7d} {r['expert']:7.2f} {r['model']:7.2f} {r['swapped']:8.2f}")


if __name__ == "__main__":
    main()
