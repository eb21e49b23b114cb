"""Which claims of a run with training replicates survive every training: tiers and run spread.

A run with `--replicates N` ranks every reducer once per training. Its report prints the ranks,
Spearman's rho and how many pairs of rows keep their order in every replicate; this script asks the
narrower question a write-up makes: is every reducer of `--upper` above every reducer of `--lower` in
every replicate (the pairs that hold, and those that do not, with the replicates where they flip)? It
also counts the (reducer, replicate) cells whose std over the runs is at most `--std` (issue 5's
target is 3 DS), and, with `--versus OTHER`, sets one replicate's row means beside another run's (the
same weights driven on another machine, say).

    python scripts/replicate_tiers.py reports/default-finetune-replicates-refit \
        --upper all,prumerge,hired,visionzip,tome,divprune,random \
        --lower qformer,hicom,storm,storm-soft,storm-nowindow [--track long] [--budget 120] \
        [--versus reports/default-finetune --replicate 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from tokenbench.run.report_replicates import replicate_ds
from tokenbench.run.report_stats import load_frame, ok, reducer_rows


def tier_pairs(ds: pd.DataFrame, upper: list[str], lower: list[str]) -> tuple[list, list]:
    """(pairs (u, l) with u's DS above l's in every replicate; the other pairs, each with the
    replicates where u is not above). ds: replicate_ds's table, rows named `reducer`."""
    missing = [r for r in upper + lower if f"`{r}`" not in ds.index]
    if missing:
        raise SystemExit(f"no finished run in every replicate for: {', '.join(missing)}")
    held, broken = [], []
    for u in upper:
        for lo in lower:
            above = ds.loc[f"`{u}`"] > ds.loc[f"`{lo}`"]
            if above.all():
                held.append((u, lo))
            else:
                broken.append((u, lo, [int(s) for s in above.index[~above]]))
    return held, broken


def rows_at(df: pd.DataFrame, track: str, budget: int) -> pd.DataFrame:
    """The finished rows on `track`: reduced rows at `budget`, a keep-every-token row at its own."""
    at_track = ok(df[df["track"] == track])
    return pd.concat([reducer_rows(at_track, rid, budget) for rid in dict.fromkeys(at_track["reducer"])])


def run_std(df: pd.DataFrame, track: str, budget: int) -> pd.DataFrame:
    """Std of DS over the runs of every (reducer, replicate) on `track` at `budget`."""
    rows = rows_at(df, track, budget)
    return rows.groupby(["reducer", "replicate"])["ds"].agg(["mean", "std", "count"]).reset_index()


def versus(
    df: pd.DataFrame, other: pd.DataFrame, track: str, replicate: int, budget: int = 120
) -> pd.DataFrame:
    """Per reducer: this run's replicate `replicate` and the other run's replicate 0, mean and std of DS
    over their runs on `track` at `budget`, and the difference of the means."""
    def stats(frame: pd.DataFrame, rep: int) -> pd.DataFrame:
        rows = rows_at(frame, track, budget)
        return rows[rows["replicate"] == rep].groupby("reducer")["ds"].agg(["mean", "std"])

    here, there = stats(df, replicate), stats(other, 0)
    out = pd.merge(here, there, left_index=True, right_index=True, suffixes=("_here", "_other"))
    out["difference"] = out["mean_here"] - out["mean_other"]
    out["within_larger_std"] = out["difference"].abs() <= out[["std_here", "std_other"]].max(axis=1)
    return out.sort_values("mean_other", ascending=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a `tokenbench run` output folder with training replicates")
    ap.add_argument("--upper", required=True, help="comma list of reducers expected above")
    ap.add_argument("--lower", required=True, help="comma list of reducers expected below")
    ap.add_argument("--track", default="long")
    ap.add_argument("--budget", type=int, default=120)
    ap.add_argument("--std", type=float, default=3.0, help="the run-std threshold counted (default 3)")
    ap.add_argument("--versus", type=Path, help="another run folder; its replicate 0 is compared")
    ap.add_argument("--replicate", type=int, default=0, help="this run's replicate compared (--versus)")
    args = ap.parse_args()
    df = load_frame(args.run / "results.csv")
    ds = replicate_ds(df, args.budget, args.track)
    upper, lower = args.upper.split(","), args.lower.split(",")
    held, broken = tier_pairs(ds, upper, lower)
    print(f"DS per replicate on {args.track} @ {args.budget}:\n{ds.round(1).to_string()}\n")
    print(f"{len(held)} of {len(held) + len(broken)} (upper, lower) pairs hold in every replicate")
    for u, lo, reps in broken:
        print(f"  {u} not above {lo} in replicate(s) {reps}")
    spread = run_std(df, args.track, args.budget)
    small = int((spread["std"] <= args.std).sum())
    print(f"\nrun std <= {args.std:g} in {small} of {len(spread)} (reducer, replicate) cells")
    print(spread.pivot(index="reducer", columns="replicate", values="std").round(2).to_string())
    if args.versus:
        other = load_frame(args.versus / "results.csv")
        table = versus(df, other, args.track, args.replicate, args.budget)
        print(f"\nreplicate {args.replicate} here vs {args.versus} (replicate 0), DS on {args.track}:")
        print(table.round(2).to_string())
        print(f"{int(table['within_larger_std'].sum())} of {len(table)} differences within the larger "
              "of the two run stds")


if __name__ == "__main__":
    main()
