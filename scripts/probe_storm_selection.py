"""Why does SToRM @ 120 drive below `random`? Its supervision, its predictor's fit, or its output.

SToRM keeps, per frame, the top-K tokens of a predictor trained (l1, lambda = 50) to imitate the
pseudo-labels: the attention the visual tokens receive in the frozen LLM's last layer in an all-token
pass (tokenbench.train.pseudo_labels). Over five trainings `random` @ 120 drove ahead of SToRM @ 120 in
13 of 15 (training, track) pairs, and ahead of its anchors-only variant too (docs/results.md). This
probe separates three suspects, every variant keeping K_t = `frame_budgets(120, 6)` = 20 tokens of each
frame and every one plugged into the shipped all-token model unadapted (its projector and head, raw
encoder tokens in, the same frozen LLM), so the variants differ in nothing but which tokens they keep:

    label-top       per frame the K tokens with the largest pseudo-labels of *this step's* window,
                    from an all-token pass of the same frozen model every step: exactly the selection
                    SToRM's predictor is trained to imitate (an oracle of its target, not a method)
    label-bottom    the K smallest pseudo-labels: the control (if it drives as well as label-top, the
                    labels do not mark what the policy needs)
    predictor-top   the shipped storm-anchors@120 predictor's top-K per frame (eq. 1 LayerNorm, the
                    mixer, the same `split_anchors` rule), but the *raw* tokens passed on
    storm-anchors   the shipped storm-anchors@120 reducer as it is: the same selection, its eq.-1
                    LayerNorm'd tokens passed on (what its own adapted projector was trained on)

`random` plugged in is `scripts/ablate_cell_coverage.py drive --variant independent --protocol plug`
(the library's random, the same policy seed: reports/ablate-cell-coverage/). A diagnostic, not a
benchmark row: no variant is registered.

    python scripts/probe_storm_selection.py openloop --out OUT [--data DIR]
    python scripts/probe_storm_selection.py drive --out OUT --variant V --track T --runs 3
    python scripts/probe_storm_selection.py table --out OUT

`openloop` writes OUT/openloop.json: on the 400 held-out expert samples, each variant's open-loop error
plugged in (and `random`'s, as tokenbench.train.evaluate draws it); how well the shipped SToRM
predictors (storm, storm-anchors @ 120, after stage 3) fit the labels, on those samples and on the
2,400 stage-3 samples they were fitted to: the share of each frame's top-K label set they keep (chance
K/N = 0.2), the median Spearman correlation of scores and labels, the score loss's l1 beside a
constant predictor's; and how much of the labels is one fixed map (the mean map's overlap with each
sample's top-K, the mass per frame, the newest frame's mean map on the 10 x 10 grid).
`drive` writes OUT/drive-<variant>-<track>.json (resumable, the record of `tokenbench drive --json`);
`table` prints both (random's drives read from --random). Finished files are never overwritten.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import reducers  # noqa: E402
from reducers.api import Context, frame_budgets  # noqa: E402
from reducers.storm import SToRM  # noqa: E402
from reducers.storm_acm import gather_tokens, split_anchors  # noqa: E402
from tokenbench.atomic import atomic_write_text  # noqa: E402

VARIANTS = ("label-top", "label-bottom", "predictor-top", "storm-anchors")
PREDICTORS = ("storm", "storm-anchors")  # shipped SToRM models whose predictor fit is measured
TRACKS = ("tiny", "short", "long")


def top_per_frame(tokens: Tensor, scores: Tensor, ctx: Context, budget: int) -> Tensor:
    """tokens [B, T*N, D], scores [B, T*N] -> the K_t highest-scored tokens of each frame [B, budget, D]
    (SToRM's categorisation rule, `split_anchors`: frame-major, ascending within a frame); sets
    ctx.source_index."""
    b, _, d = tokens.shape
    t, n = ctx.T, ctx.N
    split = split_anchors(scores.reshape(b, t, n), frame_budgets(budget, t))
    kept = gather_tokens(tokens.reshape(b, t, n, d), split.anchor_index)
    offsets = (torch.arange(t, device=tokens.device) * n)[None, :, None]
    ctx.source_index = (split.anchor_index + offsets)[:, split.anchor_valid]
    return kept[:, split.anchor_valid]


class LabelSelect(reducers.Reducer):
    """Keep each frame's K_t tokens with the largest (`end="top"`) or smallest (`"bottom"`)
    ctx.pseudo_labels [B, T*N]. tokens [B, T*N, D] -> [B, budget, D]."""

    id = "label-select"
    signals = frozenset({"pseudo_labels"})
    learned = False

    def __init__(self, budget: int = 120, *, end: str = "top", **geometry) -> None:
        super().__init__(budget, **geometry)
        if end not in ("top", "bottom"):
            raise ValueError(f"end must be 'top' or 'bottom', got {end!r}")
        self.end = end

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        labels = ctx.pseudo_labels.float()
        return top_per_frame(tokens, labels if self.end == "top" else -labels, ctx, self.budget)


class PredictorSelect(reducers.Reducer):
    """A trained SToRM's selection (eq. 1 LayerNorm, importance predictor, per-frame top-K) with the raw
    tokens passed on instead of its LayerNorm'd ones. tokens [B, T*N, D] -> [B, budget, D]."""

    id = "predictor-select"
    learned = False

    def __init__(self, storm: SToRM) -> None:
        super().__init__(storm.budget, dim=storm.dim, frames=storm.frames,
                         tokens_per_frame=storm.tokens_per_frame, text_dim=storm.text_dim,
                         key_dim=storm.key_dim)
        self.storm = storm

    def _reduce(self, tokens: Tensor, ctx: Context) -> Tensor:
        scores = self.storm.predictor(self.storm.input_norm(tokens))
        return top_per_frame(tokens, scores, ctx, self.budget)


def geometry_of(like: reducers.Reducer) -> dict:
    return dict(dim=like.dim, frames=like.frames, tokens_per_frame=like.tokens_per_frame,
                text_dim=like.text_dim, key_dim=like.key_dim)


def variant_model(variant: str, all_token, storm_anchors, own_heads: bool = False):
    """The all-token model (its projector and head; copies of them with `own_heads`, to be adapted or
    loaded) with the variant's reducer in place of `all`."""
    import copy

    from tokenbench.model.mllm import DrivingMLLM

    if variant not in VARIANTS:
        raise SystemExit(f"unknown variant {variant!r} (choose {', '.join(VARIANTS)})")
    red = storm_anchors.reducer
    if variant in ("label-top", "label-bottom"):
        reducer = LabelSelect(red.budget, end=variant.split("-")[1], **geometry_of(red))
    elif variant == "predictor-top":
        reducer = PredictorSelect(red)
    else:
        reducer = red
    projector, head = all_token.projector, all_token.head
    if own_heads:
        projector, head = copy.deepcopy(projector), copy.deepcopy(head)
    model = DrivingMLLM(all_token.profile, all_token.encoder, reducer, projector, all_token.llm, head,
                        all_token.tokenizer)
    model.llm_choice, model.llm_tag = all_token.llm_choice, all_token.llm_tag
    return model.eval()


def needs_labels(variant: str) -> bool:
    return variant.startswith("label-")


def load_models(profile: str, weights: Path | None):
    from tokenbench.train import weights_dir
    from tokenbench.train.loading import load_mllm

    root = weights or weights_dir(profile)
    all_token = load_mllm(profile, "all", weights=root)
    storms = {name: load_mllm(profile, name, 120, weights=root) for name in PREDICTORS}
    return root, all_token, storms


class LabelledDriver:
    """tokenbench.model.stream.StreamingDriver with this step's pseudo-labels (an all-token pass of
    `labeller` on the same window and instruction) handed to the model's reducer."""

    def __init__(self, model, labeller, causal: str, normalise: str) -> None:
        from tokenbench.model.stream import StreamingDriver

        self.inner = StreamingDriver(model)
        self.labeller, self.causal, self.normalise = labeller, causal, normalise

    def reset(self) -> None:
        self.inner.reset()

    @torch.inference_mode()
    def step(self, rgb, bev, speed: float, instruction: str, generator=None) -> np.ndarray:
        from tokenbench.train.pseudo_labels import pseudo_labels

        window, ids, mask = self.inner.observe(rgb, bev, speed, instruction)
        labels = pseudo_labels(self.labeller, window, ids, mask, self.causal, self.normalise)
        wp = self.inner.model.forward_tokens(window, ids, mask, pseudo_labels=labels)
        return wp[0].float().cpu().numpy().astype(np.float32)


def spearman(a: Tensor, b: Tensor) -> Tensor:
    """Row-wise Spearman correlation of a, b [S, M] (ties broken by order)."""
    ra = a.argsort(1).argsort(1).float()
    rb = b.argsort(1).argsort(1).float()
    ra, rb = ra - ra.mean(1, keepdim=True), rb - rb.mean(1, keepdim=True)
    return (ra * rb).sum(1) / (ra.norm(dim=1) * rb.norm(dim=1)).clamp_min(1e-12)


def top_overlap(scores: Tensor, labels: Tensor, T: int, N: int, budget: int) -> float:
    """Mean share of the per-frame top-K label sets that the per-frame top-K of `scores` keeps."""
    budgets = frame_budgets(budget, T)
    a = split_anchors(scores.reshape(-1, T, N), budgets)
    b = split_anchors(labels.reshape(-1, T, N), budgets)
    shared = total = 0
    for t, k in enumerate(budgets):
        x, y = a.anchor_index[:, t, :k], b.anchor_index[:, t, :k]
        shared += int((x[:, :, None] == y[:, None, :]).any(-1).sum())
        total += y.numel()
    return shared / max(1, total)


@torch.inference_mode()
def labels_of(all_token, bank, samples, pseudo) -> Tensor:
    """The pseudo-labels [S, T*N] of `samples` (an all-token pass each, as the trainer computes them)."""
    from tokenbench.train.pseudo_labels import sample_labels

    return sample_labels(all_token, bank, samples, pseudo.causal, pseudo.normalise, batch=32)


def predictor_scores(red: SToRM, bank, samples) -> Tensor:
    """A SToRM reducer's unscaled scores W5 U [S, T*N] on `samples` (eq. 1 LayerNorm + predictor)."""
    out = []
    for s in range(0, len(samples), 32):
        idx = torch.arange(s, min(s + 32, len(samples)))
        out.append(red.predictor(red.input_norm(bank.window(samples.frame_index[idx]).tokens)).float())
    return torch.cat(out)


def fit_to_labels(scores: Tensor, labels: Tensor, T: int, N: int, budget: int) -> dict:
    """How well scores [S, T*N] fit labels [S, T*N]: per-frame top-K overlap, median Spearman, the
    score loss's l1 (beside that of a constant predictor at the labels' mean, 1 / (T*N) under sum1)."""
    return {
        "top_overlap": round(top_overlap(scores, labels, T, N, budget), 4),
        "spearman_median": round(float(spearman(scores, labels).median()), 4),
        "score_l1": round(float((scores - labels).abs().mean()), 6),
        "score_l1_constant": round(float((labels.mean() - labels).abs().mean()), 6),
    }


def label_prior(labels: Tensor, T: int, N: int, budget: int) -> dict:
    """How much of the labels [S, T*N] is one fixed map: the mean map's per-frame top-K overlap with each
    sample's top-K and the median Spearman of each sample with it; the newest frame's mean map (grid)."""
    prior = labels.mean(0, keepdim=True).expand_as(labels)
    side = int(round(N ** 0.5))
    newest = labels.mean(0).view(T, N)[-1] * T * N  # 1 = the uniform label
    return {
        "prior_top_overlap": round(top_overlap(prior, labels, T, N, budget), 4),
        "prior_spearman_median": round(float(spearman(prior, labels).median()), 4),
        "frame_mass": [round(float(m), 4) for m in labels.view(-1, T, N).sum(2).mean(0)],
        "newest_frame_map": [[round(float(v), 2) for v in row] for row in newest.view(side, side)],
    }


class Stage3Data(NamedTuple):
    """What the stage-3 commands share: the shipped models, a trainer on DATA, its stage-3 samples with
    their cached pseudo-labels, and the held-out samples with theirs."""

    profile: Any
    root: Path
    all_token: Any
    storms: dict
    trainer: Any
    recipe: Any
    bank: Any
    samples: Any
    labels: Tensor
    held_bank: Any
    held: Any
    held_labels: Tensor


def stage3_data(args: argparse.Namespace) -> Stage3Data:
    """Load Stage3Data (inside `torch_threads`: the held-out labels take an all-token pass each)."""
    from tokenbench.profiles import get_profile
    from tokenbench.train.trainer import Trainer
    from tokenbench.train.weights_dirs import default_data_dir

    prof = get_profile(args.profile)
    root, all_token, storms = load_models(args.profile, args.weights)
    trainer = Trainer(prof, root, args.data or default_data_dir(prof.name), None, "base", progress=True)
    recipe = trainer.recipe.replicated_fit()
    trainer.encoder()
    trainer.all_token()  # the stage-3 samples' cached pseudo-labels are keyed by its hash
    held_bank, held = trainer.bank("heldout"), trainer.samples("heldout")
    return Stage3Data(prof, root, all_token, storms, trainer, recipe, trainer.bank(trainer.adapt_split),
                      trainer.adapt_samples(), trainer.labels(), held_bank, held,
                      labels_of(all_token, held_bank, held, recipe.pseudo))


@torch.inference_mode()
def openloop(args: argparse.Namespace) -> None:
    from tokenbench.train.threads import torch_threads

    path = args.out / "openloop.json"
    if path.exists():
        raise SystemExit(f"{path} exists: finished results are not overwritten")
    with torch_threads(args.threads):
        d = stage3_data(args)
        root, all_token, storms, pseudo = d.root, d.all_token, d.storms, d.recipe.pseudo
        t, n = d.profile.frames, d.profile.tokens_per_frame
        bank, samples, labels = d.held_bank, d.held, d.held_labels
        train_bank, train_samples, train_labels = d.bank, d.samples, d.labels  # what stage 3 fitted
        record: dict = {"samples": len(samples), "train_samples": len(train_samples), "weights": str(root),
                        "pseudo": pseudo.__dict__, "chance_overlap": frame_budgets(120, t)[0] / n,
                        "label_top_mass": round(top_per_frame_mass(labels, t, n, 120), 4),
                        "labels": label_prior(labels, t, n, 120), "predictors": {}, "plug": {}}
        for name, model in storms.items():
            record["predictors"][name] = {
                "heldout": fit_to_labels(predictor_scores(model.reducer, bank, samples), labels,
                                         t, n, 120),
                "train": fit_to_labels(predictor_scores(model.reducer, train_bank, train_samples),
                                       train_labels, t, n, 120),
            }
        for variant in VARIANTS:
            model = variant_model(variant, all_token, storms["storm-anchors"])
            record["plug"][variant] = plug_errors(model, bank, samples, labels if needs_labels(variant)
                                                  else None)
        from reducers.random_select import RandomSelect

        random_model = variant_model("predictor-top", all_token, storms["storm-anchors"])
        random_model.reducer = RandomSelect(120, **geometry_of(storms["storm-anchors"].reducer))
        record["plug"]["random"] = plug_errors(random_model, bank, samples, None)
        record["plug"]["all"] = plug_errors(all_token, bank, samples, None)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record, indent=1, sort_keys=True) + "\n")
    print(json.dumps(record, indent=1, sort_keys=True))


ADAPTED = ("label-top", "label-bottom")  # the oracle selections, adapted with the stage-3 recipe


def train(args: argparse.Namespace) -> None:
    """Adapt projector + head to each oracle selection with the stage-3 recipe of every reducer (the
    same samples, steps, seed; the cached pseudo-labels in ctx, as SToRM's stage 3 gets them)."""
    from safetensors.torch import save_file

    from tokenbench.atomic import atomic_path
    from tokenbench.train.adapt import adapt_reducer
    from tokenbench.train.checkpoints import prefixed
    from tokenbench.train.threads import torch_threads

    args.out.mkdir(parents=True, exist_ok=True)
    record_path = args.out / "train.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    with torch_threads(args.threads):
        d = stage3_data(args)
        all_token, storms, root, recipe = d.all_token, d.storms, d.root, d.recipe
        bank, samples, labels, held_bank, held, held_labels = (d.bank, d.samples, d.labels, d.held_bank,
                                                               d.held, d.held_labels)
        for variant in ADAPTED:
            path = args.out / f"{variant}.safetensors"
            if path.exists() and variant in record:
                print(f"{variant}: adapted ({path})")
                continue
            model = variant_model(variant, all_token, storms["storm-anchors"], own_heads=True)
            fit = adapt_reducer(model, bank, samples, recipe, labels, progress=True)
            tensors = {**prefixed(model.projector, "projector"), **prefixed(model.head, "head")}
            with atomic_path(path) as tmp:
                save_file({k: v.contiguous() for k, v in tensors.items()}, tmp,
                          metadata={"variant": variant, "weights": str(root)})
            with torch.inference_mode():
                errors = plug_errors(model, held_bank, held, held_labels)
            record[variant] = {"fit": fit.to_dict(), "samples": len(samples), "open_loop": errors}
            atomic_write_text(record_path, json.dumps(record, indent=1, sort_keys=True) + "\n")
            print(f"{variant}: adapted in {fit.seconds:.0f} s")


# Predictor-only fits of a fresh storm-anchors predictor to the cached stage-3 labels: (label scale,
# steps). "mean1" multiplies the labels by T*N (mean 1) and divides lambda by T*N, the same loss as a
# function of s / (T*N): the same objective and selection, only the scores' parametrisation differs.
PREDICTOR_FITS = {"recipe": ("sum1", 150), "mean1": ("mean1", 150), "recipe-x4": ("sum1", 600)}


def fit_predictors(args: argparse.Namespace) -> None:
    """The predictor alone (eq. 1 LayerNorm + mixer; no waypoint loss, no projector) fitted to the stage-3
    samples' labels with stage 3's optimiser, batches and seed; its fit on the held-out samples."""
    import dataclasses

    from tokenbench.model.build import build_reducer
    from tokenbench.train.loop import fit
    from tokenbench.train.threads import torch_threads

    path = args.out / "predictor-fits.json"
    record: dict = json.loads(path.read_text()) if path.exists() else {}
    if all(name in record for name in PREDICTOR_FITS):
        raise SystemExit(f"{path} holds every fit: finished results are not overwritten")
    args.out.mkdir(parents=True, exist_ok=True)
    with torch_threads(args.threads):
        d = stage3_data(args)
        prof, all_token, recipe = d.profile, d.all_token, d.recipe
        bank, samples, labels, held_bank, held, held_labels = (d.bank, d.samples, d.labels, d.held_bank,
                                                               d.held, d.held_labels)
        t, n = prof.frames, prof.tokens_per_frame
        for name, (scale, steps) in PREDICTOR_FITS.items():
            if name in record:  # resumable: a finished fit is kept
                continue
            factor = float(t * n) if scale == "mean1" else 1.0
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(recipe.seed)  # stage 3's initialisation (trainer.with_reducer)
                red = build_reducer(prof, "storm-anchors", 120, all_token.hidden)
            weight = red.score_weight / factor

            def loss_fn(idx: Tensor, step: int, red=red, factor=factor, weight=weight) -> Tensor:
                z = red.input_norm(bank.window(samples.frame_index[idx]).tokens)
                return weight * (red.predictor(z).float() - labels[idx] * factor).abs().mean()

            red.train()
            report = fit(list(red.parameters()), loss_fn, len(samples), dataclasses.replace(recipe.adapt,
                         steps=steps), recipe.seed, f"predictor fit {name}", True)
            red.eval()
            with torch.inference_mode():
                held_scores = predictor_scores(red, held_bank, held) / factor
                train_scores = predictor_scores(red, bank, samples) / factor
            record[name] = {"label_scale": scale, "steps": steps, "fit": report.to_dict(),
                            "heldout": fit_to_labels(held_scores, held_labels, t, n, 120),
                            "train": fit_to_labels(train_scores, labels, t, n, 120)}
            atomic_write_text(path, json.dumps(record, indent=1, sort_keys=True) + "\n")
            print(name, json.dumps(record[name]))


# SToRM refitted in stage 3 with the predictor's scores in units of the uniform label (score_scale =
# 1 / (T*N), reducers/storm.py): the same recipe, samples, steps, seed and initial weights as the shipped
# stage 3, only the scores' conditioning differs. "storm-refit" is the control: score_scale 1 (as shipped)
# on the same data folder, so that the data a refit draws (collected again by the shipped float16 models)
# is not mistaken for the scale's effect.
SCALED = {"storm-scaled": "storm", "storm-anchors-scaled": "storm-anchors", "storm-refit": "storm"}


def refit_scale(name: str, t: int, n: int) -> float:
    return 1.0 if name == "storm-refit" else 1.0 / (t * n)


def refit(args: argparse.Namespace) -> None:
    """Stage 3 of storm and storm-anchors @ 120 again with score_scale = 1 / (T*N), and of storm with 1 (the
    control): OUT/<name>.safetensors (projector, head, reducer) and OUT/refit.json (open-loop errors, the
    predictor's fit to the labels)."""
    from safetensors.torch import save_file

    from tokenbench.atomic import atomic_path
    from tokenbench.train.adapt import adapt_reducer
    from tokenbench.train.checkpoints import prefixed
    from tokenbench.train.evaluate import open_loop_errors
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import with_reducer

    args.out.mkdir(parents=True, exist_ok=True)
    record_path = args.out / "refit.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    with torch_threads(args.threads):
        d = stage3_data(args)
        root, recipe, trainer = d.root, d.recipe, d.trainer
        bank, samples, labels, held_bank, held, held_labels = (d.bank, d.samples, d.labels, d.held_bank,
                                                               d.held, d.held_labels)
        t, n = d.profile.frames, d.profile.tokens_per_frame
        for name, rid in SCALED.items():
            path = args.out / f"{name}.safetensors"
            if path.exists() and name in record:
                print(f"{name}: refitted ({path})")
                continue
            model = with_reducer(trainer.base, rid, 120, recipe.seed)  # the shipped stage 3's init
            model.reducer.score_scale = scale = refit_scale(name, t, n)
            fit = adapt_reducer(model, bank, samples, recipe, labels, progress=True)
            errors = open_loop_errors(model, held_bank, held, seed=recipe.seed)
            with torch.inference_mode():
                scores = predictor_scores(model.reducer, held_bank, held) * model.reducer.score_scale
                predictor_fit = fit_to_labels(scores, held_labels, t, n, 120)
            tensors = {**prefixed(model.projector, "projector"), **prefixed(model.head, "head"),
                       **prefixed(model.reducer, "reducer")}
            with atomic_path(path) as tmp:
                save_file({k: v.contiguous() for k, v in tensors.items()}, tmp,
                          metadata={"reducer": rid, "score_scale": repr(scale), "weights": str(root)})
            record[name] = {"reducer": rid, "score_scale": scale, "fit": fit.to_dict(),
                            "open_loop": errors, "predictor_heldout": predictor_fit}
            atomic_write_text(record_path, json.dumps(record, indent=1, sort_keys=True) + "\n")
            print(f"{name}: {json.dumps(record[name])}")


def top_per_frame_mass(labels: Tensor, T: int, N: int, budget: int) -> float:
    """Mean label mass of the per-frame top-K sets (0.2 for uniform labels at K = 20 of N = 100)."""
    split = split_anchors(labels.reshape(-1, T, N), frame_budgets(budget, T))
    kept = torch.gather(labels.reshape(-1, T, N), 2, split.anchor_index)[:, split.anchor_valid]
    return float(kept.sum(1).mean() / labels.sum(1).mean())


def plug_errors(model, bank, samples, labels: Tensor | None) -> dict:
    """Open-loop l1 / ADE / FDE (metres) of a plugged-in variant on the held-out samples; batches and
    generators as tokenbench.train.evaluate.open_loop_errors (so `random` matches its numbers)."""
    from tokenbench.train.objective import step_generator

    l1 = ade = fde = 0.0
    for i, s in enumerate(range(0, len(samples), 32)):
        idx = torch.arange(s, min(s + 32, len(samples)))
        wp = model.forward_tokens(bank.window(samples.frame_index[idx]), samples.text_ids[idx],
                                  samples.text_mask[idx], generator=step_generator(0, i),
                                  pseudo_labels=None if labels is None else labels[idx])
        err = wp - samples.target[idx]
        dist = err.norm(dim=-1)
        l1 += float(err.abs().mean(dim=(1, 2)).sum())
        ade += float(dist.mean(dim=1).sum())
        fde += float(dist[:, -1].sum())
    k = len(samples)
    return {"l1": round(l1 / k, 4), "ade": round(ade / k, 4), "fde": round(fde / k, 4)}


def drive(args: argparse.Namespace) -> None:
    from tokenbench.agent import ModelPolicy
    from tokenbench.sim.evaluate import evaluate
    from tokenbench.train.recipe import Recipe

    torch.set_num_threads(1)
    finetune = args.protocol == "finetune"
    path = args.out / f"{args.variant}.safetensors"
    if args.variant in SCALED and not finetune:
        raise SystemExit(f"{args.variant} is a stage-3 refit: drive it with --protocol finetune")
    if finetune and args.variant in SCALED and not path.exists():
        raise SystemExit(f"{path} is missing: `refit --out {args.out}` trains {', '.join(SCALED)}")
    if finetune and args.variant not in SCALED and (args.variant not in ADAPTED or not path.exists()):
        raise SystemExit(f"{path} is missing: `train --out {args.out}` adapts {', '.join(ADAPTED)}")
    if args.variant in SCALED:
        drive_refitted(args)
        return
    root, all_token, storms = load_models(args.profile, args.weights)
    model = variant_model(args.variant, all_token, storms["storm-anchors"], own_heads=finetune)
    if finetune:
        from safetensors.torch import load_file

        from tokenbench.train.checkpoints import load_prefixed

        tensors = load_file(str(path))
        load_prefixed(model.projector, tensors, "projector", path)
        load_prefixed(model.head, tensors, "head", path)
    policy = ModelPolicy(model.eval(), seed=args.seed, name=f"probe:{args.variant}:{args.protocol}")
    if needs_labels(args.variant):
        pseudo = Recipe.for_profile(model.profile).pseudo
        policy.driver = LabelledDriver(model, all_token, pseudo.causal, pseudo.normalise)
    config = {"variant": args.variant, "protocol": args.protocol, "profile": args.profile,
              "weights": str(root)}
    routes = args.routes.split(",") if args.routes else None
    prefix = "drive-" if not finetune else "drive-finetune-"  # plug drives keep the shorter name
    name = f"{prefix}{args.variant}-{args.track}" + (f"-{'-'.join(routes)}" if routes else "")
    args.out.mkdir(parents=True, exist_ok=True)
    _, summary = evaluate(args.track, policy, seed=args.seed, runs=args.runs, route_ids=routes,
                          results_path=args.out / f"{name}.json", agent_config=config)
    ds = summary["ds"]
    print(f"{args.variant} ({args.protocol}) {args.track}: DS {ds['mean']:.1f} ± {ds['std']:.1f}  "
          f"RC {summary['rc']['mean']:.1f}  IS {summary['is']['mean']:.2f}")


def drive_summary(args: argparse.Namespace, variant: str, track: str) -> dict | None:
    """A finished drive's summary: this probe's, or `random` plugged in from the cell-coverage ablation."""
    f = (args.random / f"drive-plug-independent-{track}.json" if variant == "random"
         else args.out / f"drive-{variant}-{track}.json")
    return json.loads(f.read_text()).get("summary") if f.exists() else None


def drive_refitted(args: argparse.Namespace) -> None:
    """Drive a SCALED refit exactly as `tokenbench drive` drives the registered reducer it refits."""
    from safetensors.torch import load_file

    from tokenbench.agent import ModelPolicy
    from tokenbench.sim.evaluate import evaluate
    from tokenbench.train import weights_dir
    from tokenbench.train.checkpoints import load_prefixed
    from tokenbench.train.loading import load_mllm

    root = args.weights or weights_dir(args.profile)
    rid, path = SCALED[args.variant], args.out / f"{args.variant}.safetensors"
    model = load_mllm(args.profile, rid, 120, weights=root)
    tensors = load_file(str(path))
    for part in ("projector", "head", "reducer"):
        load_prefixed(getattr(model, part), tensors, part, path)
    model.reducer.score_scale = float(load_file_metadata(path)["score_scale"])
    policy = ModelPolicy(model.eval(), seed=args.seed, name=f"probe:{args.variant}:finetune")
    config = {"variant": args.variant, "protocol": "finetune", "profile": args.profile, "weights": str(root)}
    routes = args.routes.split(",") if args.routes else None
    name = f"drive-finetune-{args.variant}-{args.track}" + (f"-{'-'.join(routes)}" if routes else "")
    _, summary = evaluate(args.track, policy, seed=args.seed, runs=args.runs, route_ids=routes,
                          results_path=args.out / f"{name}.json", agent_config=config)
    ds = summary["ds"]
    print(f"{args.variant} (finetune) {args.track}: DS {ds['mean']:.1f} ± {ds['std']:.1f}  "
          f"RC {summary['rc']['mean']:.1f}  IS {summary['is']['mean']:.2f}")


def load_file_metadata(path: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return f.metadata() or {}


def table(args: argparse.Namespace) -> None:
    path = args.out / "openloop.json"
    record = json.loads(path.read_text()) if path.exists() else {}
    plug = record.get("plug", {})
    print(f"{'variant (plug)':16s} {'open-loop l1 / ADE / FDE (m)':>30s}"
          + "".join(f" {t + ' DS / RC / IS':>26s}" for t in TRACKS))
    for variant in ("all", "random", *VARIANTS):
        ol = plug.get(variant)
        cells = [f"{ol['l1']:.3f} / {ol['ade']:.3f} / {ol['fde']:.3f}" if ol else "-"]
        for t in TRACKS:
            s = drive_summary(args, variant, t)
            cells.append(f"{s['ds']['mean']:.1f} ± {s['ds']['std']:.1f} / {s['rc']['mean']:.1f} / "
                         f"{s['is']['mean']:.2f}" if s else "-")
        print(f"{variant:16s} {cells[0]:>30s}" + "".join(f" {c:>26s}" for c in cells[1:]))
    adapted_path = args.out / "train.json"
    adapted = json.loads(adapted_path.read_text()) if adapted_path.exists() else {}
    refitted_path = args.out / "refit.json"
    refitted = json.loads(refitted_path.read_text()) if refitted_path.exists() else {}
    for variant in (*ADAPTED, *SCALED):
        ol = {**adapted, **refitted}.get(variant, {}).get("open_loop")
        cells = [f"{ol['l1']:.3f} / {ol['ade']:.3f} / {ol['fde']:.3f}" if ol else "-"]
        for t in TRACKS:
            f = args.out / f"drive-finetune-{variant}-{t}.json"
            s = json.loads(f.read_text()).get("summary") if f.exists() else None
            cells.append(f"{s['ds']['mean']:.1f} ± {s['ds']['std']:.1f} / {s['rc']['mean']:.1f} / "
                         f"{s['is']['mean']:.2f}" if s else "-")
        print(f"{variant + ' (ft)':16s} {cells[0]:>30s}" + "".join(f" {c:>26s}" for c in cells[1:]))
    for name, fits in record.get("predictors", {}).items():
        for split, fit in fits.items():
            print(f"{name} predictor vs labels ({split}): per-frame top-K overlap {fit['top_overlap']:.3f} "
                  f"(chance {record['chance_overlap']:.2f}), median Spearman {fit['spearman_median']:.3f}, "
                  f"score l1 {fit['score_l1']:.5f} (constant predictor {fit['score_l1_constant']:.5f})")
    if "label_top_mass" in record:
        lab = record["labels"]
        print(f"label mass of the per-frame top-K sets: {record['label_top_mass']:.3f} (uniform 0.20); "
              f"the mean label map keeps {lab['prior_top_overlap']:.3f} of a sample's top-K (median "
              f"Spearman {lab['prior_spearman_median']:.3f}); mass per frame, oldest first: "
              f"{lab['frame_mass']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("openloop", "train", "fit", "refit", "drive", "table"):
        p = sub.add_parser(name)
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--profile", default="default")
        p.add_argument("--weights", type=Path, default=None, help="weights directory (default: shipped)")
    o = sub.choices["openloop"]
    o.add_argument("--data", type=Path, default=None, help="data directory (default: the profile's)")
    o.add_argument("--threads", type=int, default=2)
    for name in ("train", "fit", "refit"):
        t = sub.choices[name]
        t.add_argument("--data", type=Path, default=None, help="data directory (default: the profile's)")
        t.add_argument("--threads", type=int, default=2)
    sub.choices["table"].add_argument("--random", type=Path, default=Path("reports/ablate-cell-coverage"),
                                      help="where random's plugged-in drives are")
    d = sub.choices["drive"]
    d.add_argument("--variant", required=True, choices=(*VARIANTS, *SCALED))
    d.add_argument("--track", required=True)
    d.add_argument("--runs", type=int, default=3)
    d.add_argument("--routes", default=None, help="comma-separated route ids (default: all)")
    d.add_argument("--seed", type=int, default=0, help="seed offset of the first run")
    d.add_argument("--protocol", default="plug", choices=("plug", "finetune"),
                   help="finetune: the projector + head `train` adapted (label-top, label-bottom)")
    args = ap.parse_args()
    commands = {"openloop": openloop, "train": train, "fit": fit_predictors, "refit": refit, "drive": drive,
                "table": table}
    commands[args.cmd](args)


if __name__ == "__main__":
    main()
