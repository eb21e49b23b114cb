"""How alike two all-token models' SToRM pseudo-labels are, on the same stage-3 samples.

    python scripts/pseudo_label_agreement.py NAME=FILE NAME=FILE [...] [--budget 120] [--frames 6]
    python scripts/pseudo_label_agreement.py shipped=replicate:0 rep1=replicate:1 [--profile default]

FILE: a cached `<data>/cache/pseudo-labels-*.safetensors` ('labels' [S, T*N], each row a distribution
over the visual tokens, `tokenbench.train.pseudo_labels`). `replicate:S`: the labels that training
replicate S's all-token model (0: the recipe's own, e.g. the shipped weights; docs/model.md "Training
replicates") gives the stage-3 samples of the profile's data in $TOKENBENCH_HOME, computed once by the
trainer itself and cached there (about a minute on the default profile); the model must be trained.
Per file: how concentrated the labels are (the mass of the `budget` largest per sample, against budget / (T*N)
for uniform labels; the mean entropy against log(T*N)) and the mass per frame (oldest first). Per pair: the
median over samples of the Spearman correlation of the two label rows and the mean overlap of their
top-`budget` sets (the tokens a predictor that fits the labels exactly would keep). Files must hold the same
samples.
"""

from __future__ import annotations

import argparse
import itertools
import math

import pandas as pd
import torch
from safetensors.torch import load_file
from torch import Tensor


def concentration(labels: Tensor, budget: int, frames: int) -> dict[str, float]:
    """labels [S, T*N] -> top-budget mass, entropy and mass per frame (means over samples)."""
    p = labels.clamp_min(1e-12)
    row = {"top_mass": float(labels.topk(budget, dim=1).values.sum(1).mean()),
           "entropy": float(-(p * p.log()).sum(1).mean())}
    per_frame = labels.view(labels.shape[0], frames, -1).sum(2).mean(0)
    row.update({f"frame{t}": float(m) for t, m in enumerate(per_frame)})
    return row


def spearman(a: Tensor, b: Tensor) -> Tensor:
    """Rank correlation per row of a, b [S, K] (no ties in continuous labels) -> [S]."""
    ra, rb = (x.argsort(1).argsort(1).double() for x in (a, b))
    ra, rb = ra - ra.mean(1, keepdim=True), rb - rb.mean(1, keepdim=True)
    return (ra * rb).sum(1) / (ra.norm(dim=1) * rb.norm(dim=1))


def top_overlap(a: Tensor, b: Tensor, budget: int) -> Tensor:
    """The fraction of a's top-budget tokens that are also among b's, per row -> [S]."""
    keep_a = torch.zeros_like(a, dtype=torch.bool).scatter_(1, a.topk(budget, dim=1).indices, True)
    keep_b = torch.zeros_like(b, dtype=torch.bool).scatter_(1, b.topk(budget, dim=1).indices, True)
    return (keep_a & keep_b).sum(1).double() / budget


def replicate_labels(profile: str, replicate: int) -> Tensor:
    """Pseudo-labels [S, T*N] of training replicate `replicate`'s all-token model on the stage-3 samples
    (`Trainer.labels`: the samples and the cache stage 3 itself uses). Refuses an untrained model."""
    from tokenbench.model.build import resolve_profile
    from tokenbench.train.checkpoints import is_finished
    from tokenbench.train.trainer import Trainer
    from tokenbench.train.weights_dirs import default_data_dir, default_weights_dir, home, is_packaged

    prof = resolve_profile(profile)
    root = default_weights_dir(prof)
    trainer = Trainer(prof, root, default_data_dir(prof), None, "base", True, replicate=replicate)
    if is_packaged(root) and not is_finished(*trainer.all_token_ckpt()):
        trainer.root = home() / prof.name  # a replicate is trained beside a copy of the shipped
    checkpoints = (("encoder", trainer.encoder_ckpt()), ("all-token model", trainer.all_token_ckpt()))
    for what, (path, chash) in checkpoints:
        if not is_finished(path, chash):
            raise SystemExit(f"replicate:{replicate}: no trained {what} at {path}; train it first: "
                             f"tokenbench train --profile {prof.name} --reducers all --replicate {replicate}")
    trainer.encoder()  # loads (finished checkpoints are never retrained)
    trainer.all_token()
    return trainer.labels()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", metavar="NAME=FILE")
    ap.add_argument("--budget", type=int, default=120)
    ap.add_argument("--frames", type=int, default=6, help="T: frames per sample (default profile: 6)")
    ap.add_argument("--profile", default="default", help="profile of replicate:S sources (default: default)")
    args = ap.parse_args(argv)
    labels = {}
    for item in args.files:
        name, sep, source = item.partition("=")
        if not sep:
            raise SystemExit(f"{item!r}: expected NAME=FILE or NAME=replicate:S")
        kind, colon, replicate = source.partition(":")
        if kind == "replicate" and colon:
            if not replicate.isdigit():
                raise SystemExit(f"{item!r}: replicate:S takes S >= 0, got {replicate!r}")
            labels[name] = replicate_labels(args.profile, int(replicate))
        else:
            labels[name] = load_file(source)["labels"]
    shapes = {tuple(v.shape) for v in labels.values()}
    if len(shapes) != 1:
        raise SystemExit(f"the files hold different sample sets: shapes {sorted(shapes)}")
    (samples, tokens), = shapes
    if tokens % args.frames or not 0 < args.budget <= tokens:
        raise SystemExit(f"{tokens} tokens per sample do not fit --frames {args.frames} / "
                         f"--budget {args.budget}")
    per_file = pd.DataFrame({n: concentration(v, args.budget, args.frames) for n, v in labels.items()}).T
    print(f"{samples} samples x {tokens} tokens; uniform labels: top-{args.budget} mass "
          f"{args.budget / tokens:.3f}, entropy {math.log(tokens):.2f}")
    print(per_file.round(3).to_string())
    pairs = [{"a": a, "b": b, "spearman_median": float(spearman(labels[a], labels[b]).median()),
              "top_overlap_mean": float(top_overlap(labels[a], labels[b], args.budget).mean())}
             for a, b in itertools.combinations(labels, 2)]
    if pairs:
        print(pd.DataFrame(pairs).round(3).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
