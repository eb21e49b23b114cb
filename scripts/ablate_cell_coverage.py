"""Does `random` drive well because each grid cell has a token in every frame? A selection ablation.

The frozen encoder keeps other vehicles local to their grid cell (reports/probe-token-locality/), and
`random` keeps 20 random tokens of each of the T = 6 frames, each frame its own draw, so some token of
a given cell survives in some frame with probability 1 - 0.8^6 = 0.74. This script varies only which
cells the 20 tokens of each frame come from, with the same count per frame (`reducers.frame_budgets`)
and the same uniformly random cells:

    independent   each frame its own 20 random cells: the library's `random` (cell coverage 0.74)
    same-cells    one draw of 20 cells for the clip, kept in every frame (coverage 0.20)
    all-cells     a random order of the 100 cells dealt out in blocks of 20, newest frame first
                  (frames 5..1 disjoint, frame 0 repeats frame 5's cells; coverage 1.0)

Two protocols, as for every reducer: `finetune`, each variant adapted with the stage-3 recipe of every
reducer (`tokenbench.train.adapt`: projector and head from the shipped all-token model, encoder and LLM
frozen, the same samples, steps and seed), and `plug`, each variant on the all-token model unadapted
(no training at all, so the variants differ in nothing but the selection). Both are driven in closed
loop exactly as `tokenbench drive` drives a reducer. A diagnostic, not a benchmark row: the variants
are no methods of any paper and are not registered.

    python scripts/ablate_cell_coverage.py train --out OUT [--data DIR] [--workers 2]
    python scripts/ablate_cell_coverage.py drive --out OUT --variant V --track T --runs 3 [--protocol plug]
    python scripts/ablate_cell_coverage.py table --out OUT

`train` writes OUT/<variant>.safetensors (projector + head) and OUT/train.json (open-loop errors on the
held-out expert episodes, both protocols); `drive` writes OUT/drive-<protocol>-<variant>-<track>.json
(resumable, the record of `tokenbench drive --json`); `table` prints both. Finished files are never
retrained or overwritten.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import reducers  # noqa: E402
from reducers._ops import batched_gather  # noqa: E402
from reducers.api import Context, frame_budgets  # noqa: E402
from reducers.random_select import RandomSelect  # noqa: E402
from tokenbench.atomic import atomic_path, atomic_write_text  # noqa: E402
from tokenbench.train.checkpoints import load_prefixed, prefixed  # noqa: E402

VARIANTS = ("independent", "same-cells", "all-cells")
BASE = "random"  # the registered reducer whose model (geometry, seed, stage-3 recipe) the variants share


def cell_draw(ctx: Context, batch: int) -> Tensor:
    """[B, N] uniform keys from the context's generator (one draw per clip)."""
    gen = ctx.generator
    if not isinstance(gen, torch.Generator):
        raise ValueError(f"ctx.generator must be a torch.Generator, got {type(gen).__name__}")
    return torch.rand(batch, ctx.N, generator=gen, device=gen.device)


def same_cells_index(keys: Tensor, counts: list[int]) -> Tensor:
    """keys [B, N] -> kept indices [B, sum(counts)]: frame t keeps the counts[t] cells with the largest
    keys (the same cells in every frame with the same count), as indices t*N + cell, ascending."""
    n = keys.shape[1]
    order = keys.argsort(dim=1, descending=True)
    parts = [order[:, :k].sort(dim=1).values + t * n for t, k in enumerate(counts) if k]
    return torch.cat(parts, dim=1)


def all_cells_index(keys: Tensor, counts: list[int]) -> Tensor:
    """keys [B, N] -> kept indices [B, sum(counts)]: the cells in key order dealt out to the frames,
    newest frame first, wrapping after N (every cell kept in some frame when sum(counts) >= N)."""
    n = keys.shape[1]
    order = keys.argsort(dim=1, descending=True)
    parts, offset = [], 0
    for t in reversed(range(len(counts))):
        k = counts[t]
        if k > n:
            raise ValueError(f"frame {t} keeps {k} tokens, more than its N = {n}")
        if k:
            cells = order[:, (offset + torch.arange(k, device=keys.device)) % n]
            parts.append(cells.sort(dim=1).values + t * n)
        offset += k
    return torch.cat(parts[::-1], dim=1)


class CellSelect(reducers.Reducer):
    """Keep budget // T random cells per frame (the remainder to the newest frames), with a rule for
    which cells: `rule` = "same-cells" or "all-cells" (module docstring).

    tokens [B, T*N, D] -> [B, budget, D]; ctx.source_index [B, budget], ascending."""

    id = "random-cells"
    signals = frozenset({"generator"})
    stochastic = True
    learned = False

    def __init__(self, budget: int = 120, *, rule: str = "same-cells", **geometry) -> None:
        super().__init__(budget, **geometry)
        rules = {"same-cells": same_cells_index, "all-cells": all_cells_index}
        if rule not in rules:
            raise ValueError(f"rule must be one of {sorted(rules)}, got {rule!r}")
        self.rule, self._index = rule, rules[rule]

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        keep = self._index(cell_draw(ctx, tokens.shape[0]), frame_budgets(self.budget, ctx.T))
        ctx.source_index = keep.to(tokens.device)
        return batched_gather(tokens, ctx.source_index)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, rule={self.rule!r}"


def make_variant(variant: str, like: reducers.Reducer) -> reducers.Reducer:
    """The variant at `like`'s budget and geometry."""
    if variant not in VARIANTS:
        raise SystemExit(f"unknown variant {variant!r} (choose {', '.join(VARIANTS)})")
    geometry = dict(dim=like.dim, frames=like.frames, tokens_per_frame=like.tokens_per_frame,
                    text_dim=like.text_dim, key_dim=like.key_dim)
    if variant == "independent":
        return RandomSelect(like.budget, **geometry)
    return CellSelect(like.budget, rule=variant, **geometry)


def with_variant(base, variant: str, seed: int):
    from tokenbench.train.trainer import with_reducer

    model = with_reducer(base, BASE, base.profile.budget, seed)
    model.reducer = make_variant(variant, model.reducer)
    return model


def train(args: argparse.Namespace) -> None:
    from tokenbench.profiles import get_profile
    from tokenbench.train import weights_dir
    from tokenbench.train.adapt import adapt_reducer
    from tokenbench.train.evaluate import open_loop_errors
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer
    from tokenbench.train.weights_dirs import default_data_dir

    prof = get_profile(args.profile)
    root = args.weights or weights_dir(prof.name)
    args.out.mkdir(parents=True, exist_ok=True)
    record_path = args.out / "train.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    trainer = Trainer(prof, root, args.data or default_data_dir(prof.name), None, "base", progress=True,
                      workers=args.workers)
    recipe = trainer.recipe.replicated_fit()
    with torch_threads(args.threads):
        trainer.encoder()
        trainer.all_token()
        samples, bank = trainer.adapt_samples(), trainer.bank(trainer.adapt_split)
        heldout = trainer.bank("heldout"), trainer.samples("heldout")
        for variant in args.variants:
            path = args.out / f"{variant}.safetensors"
            if path.exists() and variant in record:
                print(f"{variant}: trained ({path})")
                continue
            model = with_variant(trainer.base, variant, recipe.seed)
            plugged = open_loop_errors(model, *heldout, seed=recipe.seed)  # before adaptation
            start = time.perf_counter()
            fit = adapt_reducer(model, bank, samples, recipe, None, progress=True)
            errors = open_loop_errors(model, *heldout, seed=recipe.seed)
            tensors = {**prefixed(model.projector, "projector"), **prefixed(model.head, "head")}
            with atomic_path(path) as tmp:
                save_file({k: v.contiguous() for k, v in tensors.items()}, tmp,
                          metadata={"variant": variant, "weights": str(root)})
            record[variant] = {"open_loop": errors, "open_loop_plug": plugged, "fit": fit.to_dict(),
                               "samples": len(samples), "seconds": round(time.perf_counter() - start, 1)}
            atomic_write_text(record_path, json.dumps(record, indent=1, sort_keys=True) + "\n")
            print(f"{variant}: open loop {errors} (plugged in, before adaptation: {plugged})")


def drive(args: argparse.Namespace) -> None:
    from tokenbench.agent import ModelPolicy
    from tokenbench.sim.evaluate import evaluate
    from tokenbench.train import weights_dir
    from tokenbench.train.loading import load_mllm

    torch.set_num_threads(1)
    path = args.out / f"{args.variant}.safetensors"
    if args.protocol == "finetune" and not path.exists():
        raise SystemExit(f"{path} is missing: run `train --out {args.out}` first")
    root = args.weights or weights_dir(args.profile)
    base = load_mllm(args.profile, BASE, weights=root, protocol="plug")  # the variants have no parameters
    model = with_variant(base, args.variant, 0)  # plug: the all-token model's projector and head
    if args.protocol == "finetune":
        tensors = load_file(str(path))
        load_prefixed(model.projector, tensors, "projector", path)
        load_prefixed(model.head, tensors, "head", path)
    policy = ModelPolicy(model.eval(), seed=args.seed, name=f"{BASE}:{args.variant}:{args.protocol}")
    config = {"variant": args.variant, "protocol": args.protocol, "profile": args.profile,
              "weights": str(root)}
    routes = args.routes.split(",") if args.routes else None
    name = f"drive-{args.protocol}-{args.variant}-{args.track}" + (f"-{'-'.join(routes)}" if routes else "")
    _, summary = evaluate(args.track, policy, seed=args.seed, runs=args.runs, route_ids=routes,
                          results_path=args.out / f"{name}.json", agent_config=config)
    ds = summary["ds"]
    print(f"{args.variant} ({args.protocol}) {args.track}: DS {ds['mean']:.1f} ± {ds['std']:.1f}  "
          f"RC {summary['rc']['mean']:.1f}  IS {summary['is']['mean']:.2f}")


def table(args: argparse.Namespace) -> None:
    record_path = args.out / "train.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    tracks = ("tiny", "short", "long")
    head = f"{'protocol':9s} {'variant':12s} {'open-loop l1 / ADE / FDE (m)':>30s}"
    print(head + "".join(f" {t + ' DS / RC / IS':>26s}" for t in tracks))
    for protocol, key in (("finetune", "open_loop"), ("plug", "open_loop_plug")):
        for variant in VARIANTS:
            ol = record.get(variant, {}).get(key)
            cells = [f"{ol['l1']:.3f} / {ol['ade']:.3f} / {ol['fde']:.3f}" if ol else "-"]
            for t in tracks:
                f = args.out / f"drive-{protocol}-{variant}-{t}.json"
                s = json.loads(f.read_text()).get("summary") if f.exists() else None
                cells.append(f"{s['ds']['mean']:.1f} ± {s['ds']['std']:.1f} / {s['rc']['mean']:.1f} / "
                             f"{s['is']['mean']:.2f}" if s else "-")
            print(f"{protocol:9s} {variant:12s} {cells[0]:>30s}" + "".join(f" {c:>26s}" for c in cells[1:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("train", "drive", "table"):
        p = sub.add_parser(name)
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--profile", default="default")
        p.add_argument("--weights", type=Path, default=None, help="weights directory (default: shipped)")
    t = sub.choices["train"]
    t.add_argument("--data", type=Path, default=None, help="data directory (default: the profile's)")
    t.add_argument("--variants", default=",".join(VARIANTS))
    t.add_argument("--workers", type=int, default=1, help="DAgger collection processes, if data is missing")
    t.add_argument("--threads", type=int, default=2)
    d = sub.choices["drive"]
    d.add_argument("--variant", required=True, choices=VARIANTS)
    d.add_argument("--track", required=True)
    d.add_argument("--runs", type=int, default=3)
    d.add_argument("--protocol", default="finetune", choices=("finetune", "plug"))
    d.add_argument("--routes", default=None, help="comma-separated route ids (default: all)")
    d.add_argument("--seed", type=int, default=0, help="seed offset of the first run")
    args = ap.parse_args()
    if args.cmd == "train":
        args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
        for v in args.variants:
            make_variant(v, RandomSelect(120))  # unknown names fail before any work
        train(args)
    else:
        {"drive": drive, "table": table}[args.cmd](args)


if __name__ == "__main__":
    main()
