"""Is the traffic's slow-down in the frozen tokens? A linear probe on the vehicle-twins pilot's pairs.

The `fit` arm of `scripts/pilot_vehicle_twins.py` trained stage 2's parts (projector, LLM, head) on
real windows and their vehicle-free twins for 1,800 steps and still reproduced only 0.15 of the
expert's slow-down for the traffic on held-out pairs. This asks where the limit sits: a ridge
regression from the frozen encoder's tokens of the real window to that slow-down, fitted on the
pilot's own pairs. If a linear read-out finds the slow-down, the encoder carries it and the limit is
in the trained parts, their loss or their training; if not, the encoder is the first suspect (a
non-linear reader, like the LLM, could still find more; a low score does not prove it absent).
Three designs share the data and the split; the default, `--design direct`:

    target y     the expert's planned speed on the vehicle-free twin less on the real window (the last
                 waypoint's forward distance / 2.5 s, m/s; `pilot_vehicle_twins.py pairs`' labels)
    features     the tokens [K*N*D] of the window's newest K frames, standardised on the fitting
                 samples: of the real window (K = 1, K = T), and of the vehicle-free twin (K = T), the
                 control: what the road and the ego speed alone predict, for no vehicle is in it
    split        by episode (a twin keeps its original's index): test = every `every`-th from the
                 first (the `fit` arm's held-out episodes), validation = every `every`-th from the
                 `every // 2 + 1`-th (picks the penalty), fitting = the rest
    scores       on test: R^2 of y, and the share where y >= 2 m/s (mean prediction / mean y, what
                 `pairs` reports for a model; selecting on the label attenuates both alike)

    paired       (`--design paired`) a ridge of the expert's planned speed, fitted on real windows and
                 their twins (as the pilot's arms are trained) or on real windows alone, scored as
                 `pairs` scores a model: reader(twin) - reader(real) against y
    loss         (`--design loss`) the paired design's twins-trained last-frame reader, fitted by Adam
                 in squared and in absolute error: does stage 2's l1 loss hold it back?
    compact      (`--design compact`) the newest-frame rows only: direct on the real and on the twin's
                 newest frame, and paired's twins-trained last-frame reader; cheap enough to compare
                 encoders (`--encoder FILE`, a `scripts/fit_encoder.py` checkpoint, replaces the
                 weights' encoder; reports/probe-encoder-steps)

    python scripts/probe_vehicle_tokens.py --out PILOT_OUT [--design direct|paired|loss|compact]
        [--encoder FILE] [--json F]
    python scripts/probe_vehicle_tokens.py --table F            # the markdown table of a record

PILOT_OUT is a `pilot_vehicle_twins.py collect` folder; the default weights are the shipped ones,
whose encoder every model of the suite shares (its tokens are a property of those weights).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import time
from pathlib import Path
from typing import NamedTuple

import torch
from safetensors.torch import load_file
from torch import Tensor

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.atomic import atomic_write_bytes  # noqa: E402
from tokenbench.profiles import get_profile  # noqa: E402
from tokenbench.train.checkpoints import load_prefixed, read_meta  # noqa: E402
from tokenbench.train.collect import load_all  # noqa: E402
from tokenbench.train.data import FeatureBank, FrameStore, SampleSet, encode_store  # noqa: E402
from tokenbench.train.loading import load_mllm  # noqa: E402
from tokenbench.train.recipe import Recipe  # noqa: E402
from tokenbench.train.weights_dirs import PACKAGED_WEIGHTS  # noqa: E402


def load_pilot():
    """scripts/pilot_vehicle_twins.py, whose folder layout and labels this probe reads (no package)."""
    spec = importlib.util.spec_from_file_location("pilot_vehicle_twins",
                                                  Path(__file__).with_name("pilot_vehicle_twins.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


PILOT = load_pilot()
PARTS = PILOT.PARTS
SPLITS = ("fit", "val", "test")
SLOW_M_S = 2.0  # the pairs where the traffic slows the expert by at least this much (as `pairs`)
# Penalties relative to the fitting sample count: a standardised feature's squared norm is about n,
# so alpha = n penalises a weight as much as one feature's whole fit; a wide grid, edges flagged.
ALPHA_OVER_N = tuple(10.0 ** (k / 2) for k in range(-6, 7))


def split_episodes(count: int, every: int) -> dict[str, list[int]]:
    """Episode indices of each split: test from 0 and validation from every // 2, each every `every`-th."""
    if every < 3:
        raise SystemExit(f"--every must be >= 3 (a test, a validation and a fitting episode), not {every}")
    val_offset = every // 2
    test = list(range(0, count, every))
    val = list(range(val_offset, count, every))
    fit = [i for i in range(count) if i % every not in (0, val_offset)]
    if not (test and val and fit):
        raise SystemExit(f"{count} episodes are too few to split with --every {every}")
    return {"fit": fit, "val": val, "test": test}


def newest_frames(bank: FeatureBank, frame_index: Tensor, frames: int) -> Tensor:
    """frame_index [S, T] -> the tokens of each window's newest `frames` frames, flat [S, frames*N*D]."""
    if not 1 <= frames <= frame_index.shape[1]:
        raise ValueError(f"frames must be in 1..{frame_index.shape[1]}, not {frames}")
    return bank.window(frame_index[:, -frames:]).tokens.flatten(1)


def ridge_path(x_fit: Tensor, y_fit: Tensor, x_evals: list[Tensor],
               alphas: list[float]) -> list[list[Tensor]]:
    """Ridge predictions for every penalty: [alpha][eval set] -> [S_eval].

    x_fit [n, p] and y_fit [n]; features are standardised on x_fit. One eigendecomposition serves every
    penalty: of the p x p Gram matrix when p <= n, else of the n x n kernel (the dual form), so a
    38,400-feature window costs an n x n problem."""
    mean, std = x_fit.mean(0), x_fit.std(0).clamp(min=1e-6)
    z = ((x_fit - mean) / std).double()
    zs = [((x - mean) / std).double() for x in x_evals]
    yc = (y_fit - y_fit.mean()).double()
    n, p = z.shape
    if p <= n:
        s, v = torch.linalg.eigh(z.T @ z)
        proj = v.T @ (z.T @ yc)  # [p]
        weights = [v @ (proj / (s + a)) for a in alphas]
    else:
        s, u = torch.linalg.eigh(z @ z.T)
        proj = u.T @ yc  # [n]
        weights = [z.T @ (u @ (proj / (s + a))) for a in alphas]
    return [[(x @ w + float(y_fit.mean())).float() for x in zs] for w in weights]


def r2(pred: Tensor, y: Tensor) -> float:
    sst = float(((y - y.mean()) ** 2).sum())
    return float("nan") if sst <= 0 else 1.0 - float(((pred - y) ** 2).sum()) / sst


def rounded(value: float) -> float | None:
    """4 decimals, and None for nan (JSON has no nan)."""
    return None if math.isnan(value) else round(value, 4)


def share(pred: Tensor, y: Tensor, threshold: float = SLOW_M_S) -> float:
    """Mean prediction over mean label where the label is >= threshold (nan where none is)."""
    slows = y >= threshold
    return float(pred[slows].mean() / y[slows].mean()) if slows.any() else float("nan")


class Split(NamedTuple):
    """One split's encoded frames and samples, for the real windows and their twins (index for index).
    (A NamedTuple, not a dataclass: the scripts are loaded from their files, outside sys.modules.)"""

    banks: dict[str, FeatureBank]
    frame_index: dict[str, Tensor]
    speed: dict[str, Tensor]  # [S] the expert's planned speed (m/s) in each part

    @property
    def y(self) -> Tensor:
        """[S] the labels' slow-down for the traffic: the twin's planned speed less the real one's."""
        return self.speed["free"] - self.speed["real"]


def encode_split(model, profile, recipe: Recipe, episodes: dict[str, list], index: list[int]) -> Split:
    banks, frame_index, speed = {}, {}, {}
    for part in PARTS:
        chosen = [episodes[part][i] for i in index]
        store = FrameStore.from_episodes(chosen)
        banks[part] = encode_store(model.encoder, store, progress=True)
        samples = SampleSet.build(store, profile.frames, profile.frame_stride, recipe.data.sample_stride,
                                  model.tokenizer, profile.text_tokens)
        frame_index[part] = samples.frame_index
        speed[part] = samples.target[:, -1, 0] / PILOT.HORIZON_S
    if not torch.equal(frame_index["real"], frame_index["free"]):
        raise SystemExit("the real and vehicle-free samples do not align index for index")
    return Split(banks, frame_index, speed)


def load_pairs(out: Path) -> dict[str, list]:
    """Every collected episode and its twin, in the same order; refuses folders whose ids disagree."""
    episodes = {}
    for part in PARTS:
        dirs = PILOT.data_dirs(out, part)
        if not dirs:
            raise SystemExit(f"{out}/data has no {part} episodes: run `pilot_vehicle_twins.py collect` first")
        episodes[part] = load_all(dirs)
    ids = {part: [(ep.meta.get("id"), ep.steps) for ep in eps] for part, eps in episodes.items()}
    if ids["real"] != ids["free"]:
        raise SystemExit(f"{out}: the real and vehicle-free episodes differ in ids or lengths")
    return episodes


def feature_sets(frames: int) -> dict[str, tuple[str, int]]:
    """name -> (part, newest frames read)."""
    return {"real, last frame": ("real", 1), "real, window": ("real", frames),
            "free, window": ("free", frames)}


def best_penalty(val_r2: list[float]) -> int:
    return max(range(len(val_r2)), key=lambda i: -math.inf if math.isnan(val_r2[i]) else val_r2[i])


# The compact design (reports/probe-encoder-steps/question.txt): the cheap rows of the other two, to
# compare encoders: the newest frame of each part, and the twins-trained last-frame speed reader.
COMPACT_FEATURES = {"real, last frame": ("real", 1), "free, last frame": ("free", 1)}


def direct_rows(splits: dict[str, Split], frames: int,
                sets: dict[str, tuple[str, int]] | None = None) -> list[dict]:
    """The slow-down y regressed on one part's tokens (the design of question.txt); `sets` name ->
    (part, newest frames read), by default `feature_sets(frames)`."""
    rows = []
    for name, (part, k) in (feature_sets(frames) if sets is None else sets).items():
        start = time.perf_counter()
        x = {s: newest_frames(splits[s].banks[part], splits[s].frame_index[part], k) for s in SPLITS}
        n = x["fit"].shape[0]
        alphas = [a * n for a in ALPHA_OVER_N]
        preds = ridge_path(x["fit"], splits["fit"].y, [x["val"], x["test"]], alphas)
        val_r2 = [r2(p[0], splits["val"].y) for p in preds]
        best = best_penalty(val_r2)
        test_pred, y = preds[best][1], splits["test"].y
        rows.append({"features": name, "part": part, "frames": k, "dims": int(x["fit"].shape[1]),
                     "alpha_over_n": ALPHA_OVER_N[best], "alpha_at_grid_edge": best in (0, len(alphas) - 1),
                     "val_r2": rounded(val_r2[best]), "test_r2": rounded(r2(test_pred, y)),
                     "test_share": rounded(share(test_pred, y)),
                     "seconds": round(time.perf_counter() - start, 1)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def pair_scores(real: Tensor, free: Tensor, test: Split) -> dict:
    """A speed reader's test scores from its predictions on the real windows and on their twins [S]."""
    y, slows = test.y, test.y >= SLOW_M_S
    return {"test_speed_r2_real": rounded(r2(real, test.speed["real"])),
            "test_speed_r2_free": rounded(r2(free, test.speed["free"])),
            "test_pair_r2": rounded(r2(free - real, y)), "test_share": rounded(share(free - real, y)),
            "test_mean_real": rounded(float(real[slows].mean())),
            "test_mean_free": rounded(float(free[slows].mean()))}


PAIRED_READERS = {  # name -> (parts fitted on, newest frames read)
    "twins-trained, last frame": (PARTS, 1),
    "twins-trained, last 2 frames": (PARTS, 2),
    "real-trained, last frame": (("real",), 1),
}


def paired_rows(splits: dict[str, Split],
                readers: dict[str, tuple[tuple[str, ...], int]] = PAIRED_READERS) -> list[dict]:
    """A linear reader of the expert's planned speed, fitted on the real windows and (twins-trained)
    their twins, as the pilot's arms are trained; scored like `pairs` scores a model: its plan on the
    vehicle-free twin less its plan on the real window, against the labels' slow-down y."""
    rows = []
    for name, (parts, k) in readers.items():
        start = time.perf_counter()
        x = {(s, part): newest_frames(splits[s].banks[part], splits[s].frame_index[part], k)
             for s in SPLITS for part in PARTS}
        x_fit = torch.cat([x["fit", part] for part in parts])
        y_fit = torch.cat([splits["fit"].speed[part] for part in parts])
        alphas = [a * x_fit.shape[0] for a in ALPHA_OVER_N]
        evals = [x["val", part] for part in parts] + [x["test", part] for part in PARTS]
        preds = ridge_path(x_fit, y_fit, evals, alphas)
        del x, x_fit
        y_val = torch.cat([splits["val"].speed[part] for part in parts])
        val_r2 = [r2(torch.cat(p[: len(parts)]), y_val) for p in preds]
        best = best_penalty(val_r2)
        real, free = preds[best][len(parts):]
        test = splits["test"]
        rows.append({"reader": name, "parts": list(parts), "frames": k, "dims": int(evals[0].shape[1]),
                     "alpha_over_n": ALPHA_OVER_N[best], "alpha_at_grid_edge": best in (0, len(alphas) - 1),
                     "val_speed_r2": rounded(val_r2[best]),
                     **pair_scores(real, free, test),
                     "seconds": round(time.perf_counter() - start, 1)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


# The loss check (question-loss.txt): one linear reader, fitted by one optimiser, in two losses.
LOSSES = ("l2", "l1")
LOSS_DECAYS = (0.0, 1e-5, 1e-4, 1e-3, 1e-2)
LOSS_STEPS = 1500
LOSS_LR = 1e-2


def reader_loss(pred: Tensor, y: Tensor, loss: str) -> Tensor:
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r} (choose {', '.join(LOSSES)})")
    err = pred - y
    return (err**2).mean() if loss == "l2" else err.abs().mean()


def fit_linear(z: Tensor, y: Tensor, loss: str, decay: float, steps: int = LOSS_STEPS,
               lr: float = LOSS_LR) -> tuple[Tensor, Tensor]:
    """A linear reader y ~ z w + b by full-batch Adam (cosine to 0) from w = 0, b = mean(y); the loss
    plus decay * |w|^2. z [n, p] standardised, y [n] -> (w [p], b [])."""
    w = torch.zeros(z.shape[1], requires_grad=True)
    b = y.mean().clone().requires_grad_(True)
    opt = torch.optim.Adam([w, b], lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        objective = reader_loss(z @ w + b, y, loss) + decay * (w**2).sum()
        opt.zero_grad()
        objective.backward()
        opt.step()
        schedule.step()
    return w.detach(), b.detach()


def loss_rows(splits: dict[str, Split]) -> list[dict]:
    """The paired design's twins-trained last-frame reader, fitted by `fit_linear` in each loss."""
    from tqdm import tqdm

    x = {(s, part): newest_frames(splits[s].banks[part], splits[s].frame_index[part], 1)
         for s in SPLITS for part in PARTS}
    x_fit = torch.cat([x["fit", part] for part in PARTS])
    mean, std = x_fit.mean(0), x_fit.std(0).clamp(min=1e-6)
    z = {key: (value - mean) / std for key, value in x.items()}
    z_fit = (x_fit - mean) / std
    del x, x_fit
    y_fit = torch.cat([splits["fit"].speed[part] for part in PARTS])
    z_val = torch.cat([z["val", part] for part in PARTS])
    y_val = torch.cat([splits["val"].speed[part] for part in PARTS])
    test = splits["test"]
    rows = []
    bar = tqdm(total=len(LOSSES) * len(LOSS_DECAYS), desc="linear readers")
    for loss in LOSSES:
        start = time.perf_counter()
        fits, val = [], []
        for decay in LOSS_DECAYS:
            w, b = fit_linear(z_fit, y_fit, loss, decay)
            fits.append((w, b))
            val.append(float(reader_loss(z_val @ w + b, y_val, loss)))
            bar.update()
        best = min(range(len(val)), key=lambda i: val[i])
        w, b = fits[best]
        real, free = z["test", "real"] @ w + b, z["test", "free"] @ w + b
        rows.append({"reader": f"{loss}, twins-trained, last frame", "loss": loss, "dims": int(w.shape[0]),
                     "decay": LOSS_DECAYS[best], "decay_at_grid_edge": best in (0, len(val) - 1),
                     "val_loss": round(val[best], 4),
                     **pair_scores(real, free, test),
                     "seconds": round(time.perf_counter() - start, 1)})
        print(json.dumps(rows[-1]), flush=True)
    bar.close()
    return rows


DESIGNS = ("direct", "paired", "loss", "compact")


def swap_encoder(model, path: Path, profile_name: str) -> dict:
    """Load a stage-1 checkpoint (`scripts/fit_encoder.py`) into `model.encoder`; returns what the
    record says of it. Refuses a checkpoint of another stage or profile, or one that does not fit."""
    meta = read_meta(path)
    if meta.get("stage") != "encoder" or meta.get("profile") != profile_name:
        raise SystemExit(f"{path}: a {meta.get('stage')!r} checkpoint of profile {meta.get('profile')!r}, "
                         f"not an encoder of profile {profile_name!r}")
    load_prefixed(model.encoder, load_file(str(path), device="cpu"), "encoder", path)
    recipe = meta.get("recipe", {})
    return {"path": str(path), "config_hash": meta["config_hash"],
            "steps": recipe.get("encoder", {}).get("steps"), "seed": recipe.get("seed")}


def probe(out: Path, weights: Path, profile_name: str, every: int, threads: int,
          design: str = "direct", encoder: Path | None = None) -> dict:
    if design not in DESIGNS:
        raise ValueError(f"unknown design {design!r} (choose {', '.join(DESIGNS)})")
    torch.set_num_threads(threads)
    profile = get_profile(profile_name)
    recipe = Recipe.for_profile(profile)
    model = load_mllm(profile, "all", weights=weights).eval()
    encoder_record = None if encoder is None else swap_encoder(model, encoder, profile_name)
    episodes = load_pairs(out)
    index = split_episodes(len(episodes["real"]), every)
    splits = {name: encode_split(model, profile, recipe, episodes, index[name]) for name in SPLITS}
    del episodes
    if design == "direct":
        rows = direct_rows(splits, profile.frames)
    elif design == "paired":
        rows = paired_rows(splits)
    elif design == "compact":
        last = "twins-trained, last frame"
        rows = direct_rows(splits, profile.frames, COMPACT_FEATURES) + paired_rows(
            splits, {last: PAIRED_READERS[last]})
    else:
        rows = loss_rows(splits)
    counts = {s: {"episodes": len(index[s]), "samples": len(splits[s].y),
                  "slows": int((splits[s].y >= SLOW_M_S).sum())} for s in SPLITS}
    test = splits["test"]
    slows = test.y >= SLOW_M_S
    labels = {f"label_{part}": rounded(float(test.speed[part][slows].mean())) for part in PARTS}
    return {"out": str(out), "weights": str(weights), "encoder": encoder_record, "profile": profile_name,
            "every": every, "design": design, "slow_m_s": SLOW_M_S, "splits": counts,
            "test_slows_labels": labels, "rows": rows}


def cells(row: dict, keys: tuple[str, ...]) -> str:
    return " | ".join("n/a" if row[k] is None else f"{row[k]:.3f}" for k in keys)


def table(record: dict) -> str:
    """Markdown: one row per feature set (direct) or per reader (paired, loss); compact: both tables."""
    if record.get("design") == "compact":
        rows = record["rows"]
        direct = {**record, "design": "direct", "rows": [r for r in rows if "features" in r]}
        readers = {**record, "design": "paired", "rows": [r for r in rows if "reader" in r]}
        return table(direct) + "\n" + table(readers).split("\n", 2)[2]  # the test line once
    test = record["splits"]["test"]
    lines = [f"Test: {test['episodes']} episodes, {test['samples']} pairs, {test['slows']} where the traffic "
             f"slows the expert by >= {record['slow_m_s']} m/s.", ""]
    if record.get("design", "direct") == "direct":
        lines += ["| features | dims | penalty / n | R² val | R² test | share test |",
                  "|---|--:|--:|--:|--:|--:|"]
        keys, name = ("val_r2", "test_r2", "test_share"), "features"
    elif record["design"] == "loss":
        lines += ["| reader | dims | decay | val loss | speed R² test (real / free) | pair R² test "
                  "| share test |", "|---|--:|--:|--:|--:|--:|--:|"]
        for r in record["rows"]:
            edge = " (grid edge)" if r["decay_at_grid_edge"] else ""
            scores = cells(r, ("test_speed_r2_real", "test_speed_r2_free", "test_pair_r2", "test_share"))
            real, free, rest = scores.split(" | ", 2)
            lines.append(f"| {r['reader']} | {r['dims']} | {r['decay']:g}{edge} | {r['val_loss']:.3f} "
                         f"| {real} / {free} | {rest} |")
        return "\n".join(lines) + "\n"
    else:
        lines += ["| reader | dims | penalty / n | speed R² val | speed R² test (real / free) | pair R² test "
                  "| share test |", "|---|--:|--:|--:|--:|--:|--:|"]
        keys, name = ("val_speed_r2", "test_speed_r2_real", "test_speed_r2_free", "test_pair_r2",
                      "test_share"), "reader"
    for r in record["rows"]:
        edge = " (grid edge)" if r["alpha_at_grid_edge"] else ""
        scores = cells(r, keys)
        if name == "reader":  # the two test speed R² in one cell
            parts = scores.split(" | ")
            scores = " | ".join([parts[0], f"{parts[1]} / {parts[2]}", *parts[3:]])
        lines.append(f"| {r[name]} | {r['dims']} | {r['alpha_over_n']:.3g}{edge} | {scores} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="a `pilot_vehicle_twins.py collect` folder")
    ap.add_argument("--weights", type=Path, default=PACKAGED_WEIGHTS / "default")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--every", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--design", choices=DESIGNS, default="direct",
                    help="direct: y from one part's tokens; paired: a speed reader scored on the pairs; "
                         "loss: one linear reader in l2 and in l1; compact: the newest-frame rows of "
                         "direct and paired (to compare encoders)")
    ap.add_argument("--encoder", type=Path, default=None,
                    help="a stage-1 checkpoint (scripts/fit_encoder.py) replacing the weights' encoder")
    ap.add_argument("--json", type=Path, default=None, help="write the record here (never overwritten)")
    ap.add_argument("--table", type=Path, default=None, help="print the table of this record and stop")
    args = ap.parse_args(argv)
    if args.table is not None:
        print(table(json.loads(args.table.read_text())), end="")
        return
    if args.out is None:
        ap.error("--out is required unless --table is given")
    if args.json is not None and args.json.exists():
        raise SystemExit(f"{args.json} exists: a finished record is never overwritten")
    record = probe(args.out, args.weights, args.profile, args.every, args.threads, args.design, args.encoder)
    if args.json is not None:
        atomic_write_bytes(args.json, (json.dumps(record, indent=1) + "\n").encode())
    print(table(record), end="")


if __name__ == "__main__":
    main()
