"""The report's PNGs (matplotlib, Agg backend: no display needed).

    pareto.png              DS against TFLOPs per (reducer, budget), log x, with the Pareto front
    budget_sweep.png        DS against budget per reducer (only for a sweep)
    predictor_complexity.png  importance-predictor MACs against T (SToRM Table VI: sliding window vs none),
                            from `importance_predictor_macs(T, N, D)` of every registered reducer that
                            has a learned predictor, at the paper's N and D
    kept_tokens.png         one frame's BEV with the tokens each reducer kept (ctx.source_index); drawn by
                            the run (it needs the model), not by `tokenbench report`

The first two come from results.csv alone; the complexity curve is a property of the reducer code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pandas as pd

from tokenbench.atomic import atomic_path, atomic_write_text

COMPLEXITY_T = (2, 4, 8, 16, 30)  # up to the paper's T = 30
KEPT_PNG, KEPT_MISSING = "kept_tokens.png", "kept_tokens.missing.txt"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:  # a reader never sees half a PNG
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")


def pareto_front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Points not dominated by a cheaper-or-equal point with a higher-or-equal DS, sorted by cost."""
    front: list[tuple[float, float]] = []
    for cost, ds in sorted(points, key=lambda p: (p[0], -p[1])):
        if not front or ds > front[-1][1]:
            front.append((cost, ds))
    return front


def _cell_means(df: pd.DataFrame, track: str) -> pd.DataFrame:
    rows = df[(df["status"] == "ok") & (df["track"] == track)]
    if rows.empty:
        return rows
    return rows.groupby(["reducer", "budget"], sort=False).agg(
        ds=("ds", "mean"), tflops=("tflops", "first"), visual_tokens=("visual_tokens", "first")).reset_index()


def plot_pareto(df: pd.DataFrame, track: str, path: Path) -> bool:
    means = _cell_means(df, track).dropna(subset=["tflops", "ds"])
    means = means[means["tflops"] > 0]
    if means.empty:
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for rid, group in means.groupby("reducer", sort=False):
        ax.scatter(group["tflops"], group["ds"], label=rid, s=30)
    front = pareto_front(list(zip(means["tflops"], means["ds"])))
    ax.plot([p[0] for p in front], [p[1] for p in front], "k--", lw=1, label="Pareto front")
    ax.set_xscale("log")
    ax.set_xlabel("TFLOPs per step (ours, 1 MAC = 1 FLOP)")
    ax.set_ylabel(f"DS (%), track {track}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    _save(fig, path)
    plt.close(fig)
    return True


def plot_budget_sweep(df: pd.DataFrame, track: str, path: Path) -> bool:
    means = _cell_means(df, track)
    total = int(df["visual_tokens"].max())
    swept = means[means["budget"] != total]
    if swept.empty or swept["budget"].nunique() < 2:
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for rid, group in swept.groupby("reducer", sort=False):
        group = group.sort_values("budget")
        ax.plot(group["budget"], group["ds"], marker="o", label=rid)
    for rid, group in means[means["budget"] == total].groupby("reducer", sort=False):
        ax.axhline(float(group["ds"].iloc[0]), ls=":", color="gray", label=f"{rid} ({total} tokens)")
    ax.set_xscale("log", base=2)
    budgets = sorted(int(b) for b in swept["budget"].unique())
    ax.set_xticks(budgets, labels=[str(b) for b in budgets])  # the swept budgets, not powers of 2
    ax.minorticks_off()
    ax.set_xlabel("visual-token budget")
    ax.set_ylabel(f"DS (%), track {track}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)
    plt.close(fig)
    return True


def has_importance_predictor(cls: type) -> bool:
    import reducers

    return cls.importance_predictor_macs is not reducers.Reducer.importance_predictor_macs


def predictor_complexity(N: int, D: int, Ts: tuple[int, ...] = COMPLEXITY_T
                         ) -> tuple[dict[str, list[int]], str]:
    """reducer id -> its importance predictor's MACs at each T, for every registered reducer that has
    one (it overrides `Reducer.importance_predictor_macs`), and where the numbers come from."""
    import torch

    import reducers

    out: dict[str, list[int]] = {}
    for rid in reducers.available():
        if not has_importance_predictor(reducers.get_class(rid)):
            continue
        with torch.device("meta"):  # the count needs shapes only; skip allocating and initialising weights
            out[rid] = [int(reducers.create(rid, budget=T, dim=D, frames=T, tokens_per_frame=N)
                            .importance_predictor_macs(T, N, D)) for T in Ts]
    return out, (f"`reducers.create(id, budget=T, dim={D}, frames=T, tokens_per_frame={N})"
                 f".importance_predictor_macs(T, {N}, {D})`: the importance predictor alone")


def same_curves(macs: dict[str, list[int]]) -> dict[str, list[int]]:
    """Reducers with identical curves (variants sharing one predictor) as one line, ids joined."""
    groups: dict[tuple[int, ...], list[str]] = {}
    for rid, values in macs.items():
        groups.setdefault(tuple(values), []).append(rid)
    return {", ".join(ids): list(values) for values, ids in groups.items()}


def plot_predictor_complexity(N: int, D: int, path: Path) -> tuple[bool, str]:
    measured, source = predictor_complexity(N, D)
    if not measured:
        return False, "no registered reducer has a learned importance predictor"
    macs = same_curves(measured)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for rid, values in macs.items():
        ax.plot(COMPLEXITY_T, [v / 1e9 for v in values], marker="o", label=rid)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("frames T")
    ax.set_ylabel("predictor GMACs per step")
    ax.set_title(f"the paper's N={N}, D={D}")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    _save(fig, path)
    plt.close(fig)
    lines = ["| T | " + " | ".join(f"`{r}` GMACs" for r in macs) + " |",
             "|---|" + "|".join("---" for _ in macs) + "|"]
    for i, T in enumerate(COMPLEXITY_T):
        lines.append(f"| {T} | " + " | ".join(f"{macs[r][i] / 1e9:.4g}" for r in macs) + " |")
    note = (f"Computed by {source} (a property of the code, not of this run's results). The paper states "
            "O(D (TN)^2) without the window and O(D (2l+1)^2 (T/kappa) N^2) with it, and quotes 2.1 / 6.2 "
            "(MLP-Mixer with / without window) and 5.4 / 11.3 (Transformer) GFLOPs at T=30 (Table IV)."
            "\n\n" + "\n".join(lines))
    return True, note


def write_plots(df: pd.DataFrame, plots_dir: Path, budget: int, track: str
                ) -> tuple[dict[str, str], dict[str, str]]:
    """Draw every plot the results allow; returns ({key: png path}, {key: note or reason})."""
    from ..profiles import PROFILES

    plots_dir = Path(plots_dir)
    files: dict[str, str] = {}
    notes: dict[str, str] = {}
    if plot_pareto(df, track, plots_dir / "pareto.png"):
        files["pareto"] = str(plots_dir / "pareto.png")
        notes["pareto"] = f"Mean DS over runs on track {track}; our TFLOPs per step."
    else:
        notes["pareto"] = "no finished cell with a measured TFLOPs"
    if plot_budget_sweep(df, track, plots_dir / "budget_sweep.png"):
        files["sweep"] = str(plots_dir / "budget_sweep.png")
    geometry = PROFILES["paper"]  # the paper's N and D, so the curve reads against its Tables IV and VI
    try:
        drawn, note = plot_predictor_complexity(geometry.tokens_per_frame, geometry.dim,
                                                plots_dir / "predictor_complexity.png")
    except Exception as err:  # a broken reducer must not cost the report
        drawn, note = False, f"{type(err).__name__}: {err}"
    if drawn:
        files["complexity"] = str(plots_dir / "predictor_complexity.png")
    notes["complexity"] = note
    if (plots_dir / KEPT_PNG).exists():
        files["kept"] = str(plots_dir / KEPT_PNG)
        meta = plots_dir / "kept_tokens.json"
        if meta.exists():
            info = json.loads(meta.read_text())
            notes["kept"] = (f"Track {info.get('track')}, route {info.get('route')}, "
                             f"step {info.get('step')}, budget {info.get('budget')}; "
                             "the current frame's kept tokens are outlined.")
    elif (plots_dir / KEPT_MISSING).exists():
        notes["kept"] = (plots_dir / KEPT_MISSING).read_text().strip()
    return files, notes


# --------------------------------------------------------------------------------------- kept tokens
def bev_to_rgb(bev: Any) -> Any:
    """uint8 [3, H, W] BEV (vehicles, drivable, markings; tokenbench.sim.spec) -> float RGB [H, W, 3]."""
    import numpy as np

    bev = np.asarray(bev, dtype=np.float32) / 255.0
    vehicles, drivable, markings = bev[0], bev[1], bev[2]
    rgb = np.stack([0.15 + 0.35 * drivable, 0.15 + 0.35 * drivable, 0.15 + 0.35 * drivable], axis=-1)
    rgb[markings > 0.5] = (0.95, 0.95, 0.95)
    rgb[vehicles > 0.5] = (0.2, 0.5, 1.0)
    return rgb


def current_frame_cells(source_index: list[int], T: int, N: int, grid: tuple[int, int]
                        ) -> list[tuple[int, int]]:
    """(row, col) grid cells of the kept tokens that belong to the current (last) frame; -1 = no source."""
    hg, wg = grid
    first_current = (T - 1) * N
    return [divmod(int(i) - first_current, wg) for i in source_index if first_current <= int(i) < T * N]


def draw_kept_tokens(probe: dict[str, Any], path: Path) -> None:
    """probe: {"bev": uint8 [3, H, W], "grid": (Hg, Wg), "T", "N", "kept": {reducer: [source indices]},
    optional "ego": (row, col)}; the current frame's kept tokens are outlined in red, the ego is a
    triangle."""
    from matplotlib.patches import Rectangle

    plt = _pyplot()
    kept = probe["kept"]
    hg, wg = probe["grid"]
    rgb = bev_to_rgb(probe["bev"])
    h, w = rgb.shape[:2]
    cols = min(4, len(kept))
    rows = math.ceil(len(kept) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    ego = probe.get("ego")  # (row, col) of the ego in the BEV raster, which does not draw it
    for ax, (rid, indices) in zip(axes.flat, kept.items()):
        ax.imshow(rgb, interpolation="nearest")
        if ego is not None:
            ax.plot(ego[1], ego[0], marker="^", color="lime", markersize=7)
        cells = current_frame_cells(indices, probe["T"], probe["N"], (hg, wg))
        ch, cw = h / hg, w / wg
        for r, c in cells:
            ax.add_patch(Rectangle((c * cw, r * ch), cw, ch, fill=False, ec="red", lw=1.2))
        learned = all(int(i) < 0 for i in indices)
        ax.set_title(f"{rid}: {'learned queries' if learned else f'{len(cells)} in this frame'}", fontsize=8)
    _save(fig, path)
    plt.close(fig)


def write_kept_tokens(run_dir: Any, config: Any, runtime: dict[str, Any]) -> None:
    """Ask the evaluator for one frame's kept tokens and draw them; on failure, leave the reason."""
    from .evaluate import load_evaluator

    plots_dir = Path(run_dir.plots_dir)
    if (plots_dir / KEPT_PNG).exists():  # drawn by an earlier pass of this run (same configuration)
        return
    plots_dir.mkdir(parents=True, exist_ok=True)
    (plots_dir / KEPT_MISSING).unlink(missing_ok=True)
    budgets = sorted(config.budgets)
    budget = budgets[len(budgets) // 2]  # the middle of a sweep
    ids = list(config.reducers)[:16]  # a 4 x 4 grid of panels at most
    try:
        evaluator = load_evaluator(config, runtime)
        probe = evaluator.kept_tokens(ids, budget, config.tracks[0])
        draw_kept_tokens(probe, plots_dir / KEPT_PNG)
        atomic_write_text(plots_dir / "kept_tokens.json", json.dumps(
            {"track": probe.get("track", config.tracks[0]), "route": probe.get("route"),
             "step": probe.get("step"), "budget": budget,
             "kept": {k: [int(i) for i in v] for k, v in probe["kept"].items()}}) + "\n")
    except Exception as err:  # the picture is optional; the results are already safe
        (plots_dir / KEPT_PNG).unlink(missing_ok=True)
        atomic_write_text(plots_dir / KEPT_MISSING, f"{type(err).__name__}: {err}\n")
