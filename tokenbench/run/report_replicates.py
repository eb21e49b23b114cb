"""The report's tables over training replicates (`tokenbench run --replicates N`): each replicate's DS,
the gap to the keep-every-token row within each replicate, and each reducer's rank in each replicate
with the agreement between the replicates' orders (Spearman's rho, pairs kept in every replicate).

One training is one sample of the recipe; these tables show which of a ranking's comparisons survive
another training (docs/model.md, "Training replicates"). Each replicate's value for a row is the mean
over that replicate's runs (the same routes and traffic seeds in every replicate).
"""

from __future__ import annotations

import pandas as pd

from .grid import TRACKS
from .report_stats import driving, fmt, fmt_num, ok, reducer_rows, stat, table, total_tokens


def replicate_ids(df: pd.DataFrame) -> list[int]:
    return sorted(set(int(r) for r in df["replicate"]))


def table_replicates(df: pd.DataFrame, budget: int) -> str:
    """Per reducer and track: DS of each training replicate (mean over its runs), then the mean ± sample
    std over the replicates' means."""
    reps = replicate_ids(df)
    body = []
    for rid in dict.fromkeys(df["reducer"]):
        for track in [t for t in TRACKS if t in set(df["track"])]:
            rows = reducer_rows(df[df["track"] == track], rid, budget)
            if ok(rows).empty:
                continue
            means = [driving(rows[rows["replicate"] == s])["ds"][0] for s in reps]
            body.append([f"`{rid}`", track, *[fmt(m) for m in means], fmt(*stat(means)[:2])])
    return table(["reducer", "track", *[f"DS replicate {s}" for s in reps], "mean ± std over replicates"],
                 body)


def keep_all_ids(df: pd.DataFrame) -> list[str]:
    """Reducers evaluated only at the profile's T*N tokens: the keep-every-token references (`all`)."""
    return [rid for rid in dict.fromkeys(df["reducer"])
            if set(int(b) for b in df[df["reducer"] == rid]["budget"]) == {total_tokens(df)}]


def table_replicate_gaps(df: pd.DataFrame, budget: int, ref: str) -> str:
    """Per reducer that is not a keep-every-token reference, and track: DS(ref) - DS(reducer) within each
    training replicate (both means over that replicate's runs, the same traffic), then the mean ± sample
    std over replicates: the harness's separation (issue 5's "all-token - random >= 20") read over
    trainings, not one."""
    references, reps = keep_all_ids(df), replicate_ids(df)
    body = []
    for rid in [r for r in dict.fromkeys(df["reducer"]) if r not in references]:
        for track in [t for t in TRACKS if t in set(df["track"])]:
            at_track = df[df["track"] == track]
            rows, ref_rows = reducer_rows(at_track, rid, budget), reducer_rows(at_track, ref, budget)
            if ok(rows).empty or ok(ref_rows).empty:
                continue
            gaps = [driving(ref_rows[ref_rows["replicate"] == s])["ds"][0]
                    - driving(rows[rows["replicate"] == s])["ds"][0] for s in reps]
            body.append([f"`{rid}`", track, *[fmt(g) for g in gaps], fmt(*stat(gaps)[:2])])
    return table(["reducer", "track", *[f"gap replicate {s}" for s in reps], "mean ± std over replicates"],
                 body)


def replicate_ds(df: pd.DataFrame, budget: int, track: str) -> pd.DataFrame:
    """DS of every reducer (rows, at `budget`; keep-every-token references at theirs) in each training
    replicate (columns), each a mean over that replicate's runs on `track`; reducers missing a replicate
    (no finished run in it) are left out, so every column ranks the same set."""
    at_track, reps = df[df["track"] == track], replicate_ids(df)
    means: dict[str, list[float]] = {}
    for rid in dict.fromkeys(df["reducer"]):
        rows = ok(reducer_rows(at_track, rid, budget))
        if set(int(s) for s in rows["replicate"]) >= set(reps):
            means[f"`{rid}`"] = [driving(rows[rows["replicate"] == s])["ds"][0] for s in reps]
    return pd.DataFrame.from_dict(means, orient="index", columns=reps)


def rank_agreement(ds: pd.DataFrame) -> list[tuple[int, int, float]]:
    """Spearman's rho between every two replicates' DS orders (the Pearson correlation of their average
    ranks, so ties are handled as scipy.stats.spearmanr does)."""
    ranks = ds.rank(ascending=False, method="average")
    cols = list(ranks.columns)
    return [(a, b, float(ranks[a].corr(ranks[b]))) for i, a in enumerate(cols) for b in cols[i + 1:]]


def consistent_pairs(ds: pd.DataFrame) -> tuple[int, int]:
    """(pairs of rows whose DS order is the same, strictly, in every replicate; all pairs). Two rows of
    equal quality keep their order over S replicates by chance with probability 2 / 2^S (1 in 4 for 3)."""
    values = ds.to_numpy()
    pairs = [(i, j) for i in range(len(values)) for j in range(i + 1, len(values))]
    same = sum(1 for i, j in pairs if (values[i] > values[j]).all() or (values[i] < values[j]).all())
    return same, len(pairs)


def table_replicate_ranks(df: pd.DataFrame, budget: int) -> str:
    """Per track: every reducer's rank by DS within each training replicate (1 = best; ties share the
    average rank), rows ordered by the mean rank, and Spearman's rho between the replicates' orders:
    which of a ranking's comparisons survive another training of the same recipe."""
    reps, out = replicate_ids(df), []
    for track in [t for t in TRACKS if t in set(df["track"])]:
        ds = replicate_ds(df, budget, track)
        if len(ds) < 2:
            continue
        ranks = ds.rank(ascending=False, method="average")
        ranks["mean"] = ranks.mean(axis=1)
        body = [[rid, track, *[fmt_num(r[s], 3) for s in reps], fmt(r["mean"]),
                 fmt(*stat(ds.loc[rid])[:2])]
                for rid, r in ranks.sort_values("mean", kind="stable").iterrows()]
        rhos = ", ".join(f"{a}–{b} {rho:.2f}" for a, b, rho in rank_agreement(ds))
        same, pairs = consistent_pairs(ds)
        out += [table(["reducer", "track", *[f"rank replicate {s}" for s in reps], "mean rank",
                       "DS mean ± std over replicates"], body),
                f"Spearman's ρ between the replicates' orders on {track} ({len(ds)} rows; replicates a–b): "
                f"{rhos}. {same} of {pairs} pairs of rows are in the same order in every replicate (two "
                f"rows of equal quality would be by chance with probability {2 / 2 ** len(reps):.2g}).\n"]
    return "\n".join(out)

def sections(df: pd.DataFrame, budget: int) -> list[str]:
    """The report's replicate sections (headings and tables), or none for a run of one replicate."""
    if len(replicate_ids(df)) < 2:
        return []
    out = [f"## Training replicates — DS per training (budget {budget})\n", table_replicates(df, budget)]
    references = keep_all_ids(df)
    if references:
        out += [f"## Training replicates — DS below `{references[0]}` within each training "
                f"(budget {budget})\n", table_replicate_gaps(df, budget, references[0])]
    out += [f"## Training replicates — each reducer's rank in each training (budget {budget})\n",
            table_replicate_ranks(df, budget)]
    return out
