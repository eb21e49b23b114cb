"""How local are the frozen encoder's tokens? Linear probes on held-out expert frames.

A token reducer can only matter if tokens differ in what they carry. Our encoder ends in a fusion
transformer (self-attention over the 100 BEV-grid tokens, cross-attention of every token to the whole
camera image), so a token may come to describe far-away cells, and a random fifth of the tokens may
then carry nearly everything (docs/model.md, "Keeping 120 of the 600 tokens": an untested reason the
random subset predicts the expert's waypoints about as well as all tokens). This measures it, at three
points of the encoder: its fusion input (BEV CNN, pooled to the grid, + positions + speed), after the
first fusion layer, and its output (the tokens every reducer receives).

Probes are ridge regressions (closed form, inputs standardised on the fitting frames), fitted on the
first half of each directory's episodes and scored on the second half (R^2 = 1 - SSE/SST, pooled over
the outputs of a group). `tokenbench collect` cycles over a track's 16 routes with new seeds, so with
32 episodes the halves are the same routes in other traffic, as the suite's evaluation is:

    occupancy at distance d   one token (grid cell i) -> BEV occupancy of cell j (other vehicles, channel
                              0, pooled to the 10x10 grid), pooled over every (i, j) at Chebyshev distance d
    drivable at distance d    the same for channel 1 (drivable area)
    speed                     the ego speed from one token (mean over positions), from the mean of k
                              random tokens (mean over draws), from the mean of all 100
    plan, lateral             the expert's 10 waypoints' y (ego frame, metres left), the same way
    plan, beyond speed        their x (metres ahead) less what a ridge on (v, v^2) of the frame's own
                              speed predicts (fitted on the fitting frames): the forward plan that the
                              speed, which every token carries, does not already give

If tokens were local, occupancy R^2 would fall to about 0 beyond d = 1 (a BEV CNN cell sees its own and
neighbouring pixels); if a single token predicts the plan as well as all 100 do, which tokens a reducer
keeps hardly changes what the LLM can read about it.

    tokenbench collect --track tiny --episodes 32 --out DIR/tiny
    tokenbench collect --track long --episodes 32 --out DIR/long
    python scripts/probe_token_locality.py DIR/tiny DIR/long [--weights W] [--out probe.json]

(the default weights are the shipped ones; with their encoder this is a property of those weights.)
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from tokenbench.sim.dataset import load_episodes
from tokenbench.train import weights_dir
from tokenbench.train.data import FrameStore
from tokenbench.train.loading import load_mllm

TARGETS = ("speed", "plan, lateral", "plan, beyond speed")
STAGES = ("fusion input", "after layer 1", "encoder output")


def ridge_fit(x: Tensor, y: Tensor, alpha: float = 1.0) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """x [F, P], y [F, K] -> (mean, std, weights [P, K], bias [K]) of a ridge on standardised x."""
    mean, std = x.mean(0), x.std(0).clamp(min=1e-6)
    z = (x - mean) / std
    gram = z.T @ z + alpha * torch.eye(z.shape[1], dtype=z.dtype)
    bias = y.mean(0)
    return mean, std, torch.linalg.solve(gram, z.T @ (y - bias)), bias


def ridge_predict(fit: tuple[Tensor, Tensor, Tensor, Tensor], x: Tensor) -> Tensor:
    mean, std, w, bias = fit
    return ((x - mean) / std) @ w + bias


def sse_sst(pred: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Per output column: squared error and total sum of squares about the column's mean."""
    return ((pred - y) ** 2).sum(0), ((y - y.mean(0)) ** 2).sum(0)


def r2(sse: Tensor, sst: Tensor) -> float:
    """Pooled R^2 of a group of outputs; nan when the group has no variance."""
    total = float(sst.sum())
    return float("nan") if total <= 0 else 1.0 - float(sse.sum()) / total


def chebyshev(grid: tuple[int, int]) -> Tensor:
    """[N, N] Chebyshev distance between the cells of a row-major grid."""
    rows, cols = torch.meshgrid(torch.arange(grid[0]), torch.arange(grid[1]), indexing="ij")
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    return torch.maximum((rows[:, None] - rows[None]).abs(), (cols[:, None] - cols[None]).abs())


def cell_targets(bev: Tensor, channel: int, grid: tuple[int, int]) -> Tensor:
    """uint8 [F, C, H, W] -> the fraction of `channel`'s pixels set in each grid cell, [F, N] (row-major)."""
    return F.adaptive_avg_pool2d(bev[:, channel : channel + 1].float() / 255.0, grid).flatten(1)


def locality(tokens: tuple[Tensor, Tensor], target: tuple[Tensor, Tensor], dist: Tensor) -> dict[int, float]:
    """tokens (fit, test) [F, N, D], target (fit, test) [F, N] -> {d: pooled R^2 of token i -> cell j}."""
    n = dist.shape[0]
    sse, sst = torch.zeros(n, n), torch.zeros(n, n)
    for i in range(n):
        fit = ridge_fit(tokens[0][:, i], target[0])
        sse[i], sst[i] = sse_sst(ridge_predict(fit, tokens[1][:, i]), target[1])
    return {int(d): r2(sse[dist == d], sst[dist == d]) for d in dist.unique()}


def pooled_r2(fit_x: Tensor, test_x: Tensor, y: tuple[Tensor, Tensor]) -> float:
    fit = ridge_fit(fit_x, y[0])
    return r2(*sse_sst(ridge_predict(fit, test_x), y[1]))


def content(tokens: tuple[Tensor, Tensor], y: tuple[Tensor, Tensor], k: int, draws: int, seed: int) -> dict:
    """R^2 of a target from one token (mean over positions), k random tokens' mean, all tokens' mean."""
    n = tokens[0].shape[1]
    single = [pooled_r2(tokens[0][:, i], tokens[1][:, i], y) for i in range(n)]
    gen = torch.Generator().manual_seed(seed)
    subsets = [torch.randperm(n, generator=gen)[:k] for _ in range(draws)]
    random_k = [pooled_r2(tokens[0][:, s].mean(1), tokens[1][:, s].mean(1), y) for s in subsets]
    return {
        "one token": sum(single) / n,
        "one token, best position": max(single),
        f"mean of {k} random": sum(random_k) / draws,
        f"mean of all {n}": pooled_r2(tokens[0].mean(1), tokens[1].mean(1), y),
    }


@torch.inference_mode()
def encode_stages(encoder: torch.nn.Module, store: FrameStore, batch: int = 64) -> dict[str, Tensor]:
    """The tokens at each of STAGES for every frame of `store`: {stage: float32 [F, N, D]}."""
    if len(encoder.layers) < 2:
        layers = len(encoder.layers)
        raise ValueError(f"the probe reads after fusion layer 1: the encoder has {layers} layer(s)")
    seen: dict[str, Tensor] = {}
    hooks = [
        encoder.layers[0].register_forward_pre_hook(lambda m, args: seen.__setitem__(STAGES[0], args[0])),
        encoder.layers[1].register_forward_pre_hook(lambda m, args: seen.__setitem__(STAGES[1], args[0])),
    ]
    out: dict[str, list[Tensor]] = {s: [] for s in STAGES}
    try:
        for s in tqdm(range(0, len(store), batch), desc="encode frames", leave=False):
            final = encoder(store.rgb[s : s + batch], store.bev[s : s + batch], store.speed[s : s + batch])
            seen[STAGES[2]] = final.tokens
            for name in STAGES:
                out[name].append(seen[name].float().clone())
    finally:
        for h in hooks:
            h.remove()
    return {name: torch.cat(parts) for name, parts in out.items()}


def beyond_speed(x: tuple[Tensor, Tensor], speed: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
    """Forward waypoints (fit, test) [F, 10] less a ridge on (v, v^2) fitted on the fitting frames."""
    feats = tuple(torch.cat([v, v**2], dim=1) for v in speed)
    fit = ridge_fit(feats[0], x[0], alpha=1e-3)  # two inputs: nothing to regularise against
    return x[0] - ridge_predict(fit, feats[0]), x[1] - ridge_predict(fit, feats[1])


def split_stores(dirs: Sequence[Path]) -> tuple[FrameStore, FrameStore]:
    """(fit, test) frame stores: the first half of every directory's episodes to fit, the rest to test."""
    fit, test = [], []
    for d in dirs:
        episodes = load_episodes(Path(d))
        if len(episodes) < 2:
            raise SystemExit(f"{d}: the probe needs at least 2 episodes (one to fit, one to test)")
        half = len(episodes) // 2
        fit += episodes[:half]
        test += episodes[half:]
    return FrameStore.from_episodes(fit), FrameStore.from_episodes(test)


def probe(
    encoder: torch.nn.Module, stores: tuple[FrameStore, FrameStore], k: int, draws: int, seed: int
) -> dict:
    grid = tuple(encoder.config.grid)
    dist = chebyshev(grid)
    stages = [encode_stages(encoder, s) for s in stores]
    occ = [tuple(cell_targets(s.bev, ch, grid) for s in stores) for ch in (0, 1)]
    speed = tuple(s.speed.float().unsqueeze(1) for s in stores)
    lateral = tuple(s.waypoints[..., 1].float() for s in stores)
    forward = beyond_speed(tuple(s.waypoints[..., 0].float() for s in stores), speed)
    result: dict = {"frames": [len(s) for s in stores], "grid": list(grid), "k": k, "stages": {}}
    for name in tqdm(STAGES, desc="probe stages", leave=False):
        toks = (stages[0][name], stages[1][name])
        result["stages"][name] = {
            "occupancy": locality(toks, occ[0], dist),
            "drivable": locality(toks, occ[1], dist),
            "speed": content(toks, speed, k, draws, seed),
            "plan, lateral": content(toks, lateral, k, draws, seed),
            "plan, beyond speed": content(toks, forward, k, draws, seed),
        }
    return result


def table(result: dict, max_d: int = 5) -> str:
    lines = [f"frames: fit {result['frames'][0]}, test {result['frames'][1]} (held-out R^2)"]
    for target in ("occupancy", "drivable"):
        lines.append(f"\n{target}: one token (cell i) -> cell j at Chebyshev distance d")
        lines.append(f"{'stage':16s}" + "".join(f"  d={d:<4d}" for d in range(max_d + 1)))
        for name, r in result["stages"].items():
            lines.append(f"{name:16s}" + "".join(f"  {r[target][d]:6.3f}" for d in range(max_d + 1)))
    for target in TARGETS:
        lines.append(f"\n{target}: from")
        cols = list(next(iter(result["stages"].values()))[target])
        lines.append(f"{'stage':16s}" + "".join(f"  {c:>24s}" for c in cols))
        for name, r in result["stages"].items():
            lines.append(f"{name:16s}" + "".join(f"  {r[target][c]:24.3f}" for c in cols))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", type=Path, help="episode directories (`tokenbench collect --out`)")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, default=None, help="weights directory (default: shipped)")
    ap.add_argument("--k", type=int, default=20, help="random tokens per frame (default 20 = 120 / 6 frames)")
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_mllm(args.profile, weights=args.weights or weights_dir(args.profile))
    if not 0 < args.k <= model.encoder.tokens_per_frame:
        raise SystemExit(f"--k must be in 1..{model.encoder.tokens_per_frame}, got {args.k}")
    result = probe(model.encoder.eval(), split_stores(args.data), args.k, args.draws, args.seed)
    print(table(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
