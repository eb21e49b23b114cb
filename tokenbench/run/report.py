"""report.md from a run's results.csv (`tokenbench report DIR`), with tables mirroring SToRM's.

Everything comes from results.csv; only the reproducing command's --routes-per-track is read from
DIR/config.json when it is there (the CSV cannot tell "all 16 routes" from "16").

    Table I    all-token vs Q-Former vs SToRM: driving and efficiency (paper: tab:main_result)
    Table II   the same per track (paper: tab:langauto_short, plus Table I's Long rows)
    Table III  every reducer at the main budget, mean ± std over runs (paper: tab:token_reduction_comparison)
    Table IV   importance-predictor variants with their GFLOPs (paper: tab:score_predictor_comparison)
    Table V    ACM variants (paper: tab:ACM_variants)
    plus a budget sweep, training replicates, infractions per km, failures and provenance.

Statistics (report_stats.py): a cell's DS/RC/IS are means over its routes; a table entry is the
mean ± sample std over the cell's runs (SToRM reports means over three runs). With several training
replicates (`--replicates`) the entries pool the runs of every replicate, and the replicate tables
(report_replicates.py) give each replicate's mean, the mean ± std over replicates (how far a row moves
with the training) and each reducer's rank per replicate. Only cells with status "ok" enter the
statistics.
The paper's numbers sit in their own, labelled columns (see paper_tables.SOURCE).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from tokenbench.atomic import atomic_write_text

from . import paper_tables as paper
from . import report_replicates as replicates
from .grid import TRACKS
from .report_stats import (
    driving,
    first,
    fmt,
    fmt_num,
    load_frame,
    ok,
    reducer_rows,
    stat,
    table,
    total_tokens,
)
from .results import INFRACTION_TYPES

TABLE1_IDS = ("all", "qformer", "storm")
TABLE4_IDS = ("storm-transformer-nowindow", "storm-transformer", "storm-nowindow", "storm")
TABLE5_IDS = ("storm-anchors", "storm-soft", "storm")


# --------------------------------------------------------------------------------------- choices
def main_budget(df: pd.DataFrame) -> int:
    """The profile's budget if the run has it (120 for default and paper), else the largest swept budget."""
    from ..profiles import PROFILES

    budgets = sorted(set(int(b) for b in df.loc[df["visual_tokens"] == df["budget"], "budget"]))
    profiles = set(df["profile"])
    if len(profiles) == 1 and next(iter(profiles)) in PROFILES:
        b = PROFILES[next(iter(profiles))].budget
        if b in budgets:
            return b
    reduced = [b for b in budgets if b < total_tokens(df)]
    return max(reduced or budgets)


def main_track(df: pd.DataFrame) -> str:
    """LangAuto-Long's stand-in if present (the paper's default track), else the longest track run."""
    present = [t for t in TRACKS if t in set(df["track"])]
    return present[-1] if present else str(df["track"].iloc[0])


def paper_dri(row: paper.DrivingRow | None) -> list[str]:
    if row is None:
        return ["–", "–", "–"]
    return [str(row.ds), str(row.rc), str(row.is_)]


# --------------------------------------------------------------------------------------- the tables
def table1(df: pd.DataFrame, budget: int, track: str) -> str:
    body = []
    for rid in TABLE1_IDS:
        rows = reducer_rows(df[df["track"] == track], rid, budget)
        if rows.empty:
            continue
        d = driving(rows)
        big, tiny = paper.TABLE1["LLaVA-7B"].get(rid), paper.TABLE1["TinyLLaVA-1.5B"].get(rid)
        body.append([
            f"`{rid}`", fmt_num(first(rows, "visual_tokens")), fmt(*d["ds"][:2]), fmt(*d["rc"][:2]),
            fmt(*d["is"][:2], digits=2), fmt_num(first(rows, "tflops")),
            fmt_num(first(rows, "tflops_llava7b")), fmt_num(first(rows, "tflops_tinyllava")),
            fmt_num(first(rows, "peak_memory_gb")),
            fmt_num(first(rows, "fps"), 3),
            f"{big[0].ds} / {tiny[0].ds}" if big else "–",
            f"{big[1].tflops:g} / {tiny[1].tflops:g}" if big else "–",
            f"{big[1].memory_gb:g} / {tiny[1].memory_gb:g}" if big else "–",
            f"{big[1].fps:g} / {tiny[1].fps:g}" if big else "–",
        ])
    if not body:
        return "_No `all`, `qformer` or `storm` rows in this run._\n"
    return table(
        ["reducer", "visual tokens", "DS ↑", "RC ↑", "IS ↑", "TFLOPs ↓ (ours)", "TFLOPs → LLaVA-7B",
         "TFLOPs → TinyLLaVA-1.5B", "peak memory GB ↓", "FPS ↑",
         "paper DS (LLaVA-7B / TinyLLaVA)", "paper TFLOPs (LLaVA-7B / TinyLLaVA)",
         "paper memory GB (LLaVA-7B / TinyLLaVA)", "paper FPS (LLaVA-7B / TinyLLaVA)"],
        body)


def table2(df: pd.DataFrame, budget: int) -> str:
    tracks = [t for t in TRACKS if t in set(df["track"])]
    body = []
    for rid in TABLE1_IDS:
        cells = []
        any_rows = False
        for t in tracks:
            rows = reducer_rows(df[df["track"] == t], rid, budget)
            any_rows |= not rows.empty
            d = driving(rows)
            cells.append(f"{fmt(d['ds'][0])} / {fmt(d['rc'][0])} / {fmt(d['is'][0], digits=2)}")
        if not any_rows:
            continue
        paper_rows = paper.TABLE2["LLaVA-7B"].get(rid, {})
        for t in tracks:
            p = paper_rows.get(t)
            cells.append(f"{p.ds} / {p.rc} / {p.is_}" if p else "–")
        body.append([f"`{rid}`", *cells])
    if not body:
        return "_No `all`, `qformer` or `storm` rows in this run._\n"
    return table(["reducer", *[f"{t}: DS / RC / IS" for t in tracks],
                  *[f"paper {t} (LLaVA-7B)" for t in tracks]], body)


def table3(df: pd.DataFrame, budget: int, track: str) -> str:
    body = []
    for rid in dict.fromkeys(df["reducer"]):
        rows = reducer_rows(df[df["track"] == track], rid, budget)
        if rows.empty:
            continue
        d = driving(rows)
        body.append([
            f"`{rid}`", fmt_num(first(rows, "visual_tokens")), fmt(*d["ds"][:2]), fmt(*d["rc"][:2]),
            fmt(*d["is"][:2], digits=2), str(d["ds"][2]), fmt_num(first(rows, "reducer_gflops")),
            fmt_num(first(rows, "tflops")), fmt_num(first(rows, "fps"), 3), *paper_dri(paper.TABLE3.get(rid)),
        ])
    return table(["reducer", "visual tokens", "DS ↑", "RC ↑", "IS ↑", "runs", "reducer GFLOPs",
                  "TFLOPs (ours)", "FPS", "paper DS", "paper RC", "paper IS"], body)


def table_variants(df: pd.DataFrame, budget: int, track: str, ids: tuple[str, ...], labels: dict[str, str],
                   paper_rows: dict[str, Any], with_gflops: bool) -> str:
    body = []
    for rid in ids:
        rows = reducer_rows(df[df["track"] == track], rid, budget)
        if rows.empty:
            continue
        d = driving(rows)
        p = paper_rows.get(rid)
        p_dri, p_gflops = (p if with_gflops else (p, None)) if p is not None else (None, None)
        line = [labels[rid], f"`{rid}`", fmt(*d["ds"][:2]), fmt(*d["rc"][:2]), fmt(*d["is"][:2], digits=2)]
        if with_gflops:
            line.append(fmt_num(first(rows, "reducer_gflops")))
        line += paper_dri(p_dri)
        if with_gflops:
            line.append(f"{p_gflops:g}" if p_gflops is not None else "–")
        body.append(line)
    if not body:
        return f"_None of {', '.join(f'`{i}`' for i in ids)} in this run._\n"
    header = ["variant", "reducer", "DS ↑", "RC ↑", "IS ↑"] + (["reducer GFLOPs ↓"] if with_gflops else [])
    header += ["paper DS", "paper RC", "paper IS"] + (["paper GFLOPs"] if with_gflops else [])
    return table(header, body)


def table_sweep(df: pd.DataFrame, track: str) -> str:
    every = set(int(b) for b in df["budget"])
    budgets = sorted(every - {total_tokens(df)} or every)
    body = []
    for rid in dict.fromkeys(df["reducer"]):
        line = [f"`{rid}`"]
        for b in budgets:
            rows = reducer_rows(df[df["track"] == track], rid, b)
            line.append(fmt(*driving(rows)["ds"][:2]))
        body.append(line)
    return table(["reducer", *[f"DS @ {b}" for b in budgets]], body)


def table_infractions(df: pd.DataFrame, budget: int, track: str) -> str:
    cols = [f"{k}_per_km" for k in INFRACTION_TYPES]
    shown = [c for c in cols if ok(df)[c].fillna(0).abs().sum() > 0] or cols[:2]
    body = []
    for rid in dict.fromkeys(df["reducer"]):
        rows = ok(reducer_rows(df[df["track"] == track], rid, budget))
        if rows.empty:
            continue
        body.append([f"`{rid}`", fmt_num(stat(rows["km_driven"])[0], 3),
                     *[fmt(stat(rows[c])[0], digits=3) for c in shown]])
    return table(["reducer", "km driven per run", *[c.replace("_per_km", "") + " /km" for c in shown]], body)


def provenance(df: pd.DataFrame) -> str:
    keys = ["profile", "protocol", "seed", "device", "dtype", "threads", "attn_backend", "cost_device_name",
            "git_commit", "git_dirty", "tokenbench_version", "torch_version", "transformers_version",
            "highway_env_version", "python_version", "host", "cpu", "weights_hash", "config_hash"]
    body = [[k, ", ".join(str(v) for v in dict.fromkeys(df[k]) if v is not None) or "–"] for k in keys]
    return table(["field", "value(s)"], body)


def recorded_routes_per_track(run_dir: Path) -> int | str | None:
    """--routes-per-track as DIR/config.json recorded it ("all" for every route), or None when there is
    no readable config.json: the CSV's route counts cannot tell "every one of 16 routes" from "16"."""
    from ..errors import UsageError
    from .rundir import read_run_config

    try:
        config = read_run_config(run_dir).get("config", {})
    except UsageError:
        return None
    if "routes_per_track" not in config:
        return None
    return "all" if config["routes_per_track"] is None else int(config["routes_per_track"])


def reproduce_command(df: pd.DataFrame, routes_per_track: int | str | None = None) -> str:
    """The `tokenbench run` arguments that produce this CSV's grid (reconstructed from its columns;
    `routes_per_track` as recorded in config.json when known, else from the cells' route counts)."""
    import reducers as reducer_lib

    reducers = reducer_lib.spec_for(list(dict.fromkeys(df["reducer"])))
    budgets = sorted(set(int(b) for b in df["budget"]) - {total_tokens(df)}) or [int(df["budget"].iloc[0])]
    tracks = ",".join(t for t in TRACKS if t in set(df["track"]))
    routes = sorted(set(int(r) for r in ok(df)["routes"].dropna())) if len(ok(df)) else []
    parts = [f"tokenbench run --reducers {reducers}", f"--budgets {','.join(map(str, budgets))}",
             f"--tracks {tracks}", f"--runs {int(df['run'].max()) + 1}"]
    replicate_ids = replicates.replicate_ids(df)
    if len(replicate_ids) > 1:
        parts.append(f"--replicates {max(replicate_ids) + 1}")
    if routes_per_track is not None:
        parts.append(f"--routes-per-track {routes_per_track}")
    elif len(routes) == 1:
        parts.append(f"--routes-per-track {routes[0]}")
    parts += [f"--seed {int(df['seed'].iloc[0])}", f"--profile {df['profile'].iloc[0]}",
              f"--protocol {df['protocol'].iloc[0]}", f"--device {df['device'].iloc[0]}"]
    return " ".join(parts)


# --------------------------------------------------------------------------------------- the report
def render(df: pd.DataFrame, run_dir: Path, plot_files: dict[str, str], notes: dict[str, str]) -> str:
    budget, track = main_budget(df), main_track(df)
    command = reproduce_command(df, recorded_routes_per_track(run_dir))
    n_ok, n = int((df["status"] == "ok").sum()), len(df)
    n_replicates = len(replicates.replicate_ids(df))
    out = [
        "# tokenbench report\n",
        f"Generated by `tokenbench report {run_dir}` from `results.csv` alone. The numbers come from\n\n"
        f"```\n{command}\n```\n",
        f"{n_ok} of {n} cells finished ok. Main budget: **{budget}** visual tokens; main track: **{track}** "
        + ("(the stand-in for LangAuto-Long, the paper's default track). " if track == "long" else
           "(this run has no `long` track, the stand-in for the paper's default LangAuto-Long). ")
        + "Each entry is mean ± sample std over runs; a run's DS/RC/IS are means over its routes "
        "(DS, RC in %, IS in [0, 1]).\n",
        *([f"This run has {n_replicates} training replicates of every model (docs/model.md, "
           "'Training replicates'): the tables pool the runs of all of them; the table *Training "
           "replicates* gives each replicate's DS and the std over replicates, the spread that one "
           "training cannot show.\n"] if n_replicates > 1 else []),
        f"Columns headed *paper* are the paper's own numbers ({paper.SOURCE}). Our driving proxy is "
        "highway-env with small LLMs, so only orderings and ratios can be compared with them.\n",
        "TFLOPs follow the paper's convention (1 multiply-accumulate = 1 FLOP). *TFLOPs (ours)* is our whole "
        "policy step (encoder, reducer, projector, LLM prefill, head); *→ LLaVA-7B* / *→ TinyLLaVA-1.5B* is "
        "the LLM prefill of the same visual-token count (+ the paper's text) at those LLMs, comparable "
        "with the paper's TFLOPs column. FPS and peak memory are ours, on the `device` of the provenance "
        "table.\n",
        f"## Table I — all-token vs Q-Former vs SToRM (track {track}, budget {budget})\n",
        table1(df, budget, track),
        f"## Table II — per track (budget {budget}; DS / RC / IS, means over runs)\n",
        table2(df, budget),
        f"## Table III — every reducer at {budget} visual tokens (track {track})\n",
        table3(df, budget, track),
        f"## Table IV — importance-predictor variants (track {track}, budget {budget})\n",
        table_variants(df, budget, track, TABLE4_IDS, paper.TABLE4_LABELS, paper.TABLE4, with_gflops=True),
        f"## Table V — ACM variants (track {track}, budget {budget})\n",
        table_variants(df, budget, track, TABLE5_IDS, paper.TABLE5_LABELS, paper.TABLE5, with_gflops=False),
    ]
    if len(set(df["budget"]) - {total_tokens(df)}) > 1:
        out += [f"## Budget sweep — DS against budget (track {track})\n", table_sweep(df, track)]
    out += replicates.sections(df, budget)
    out += [f"## Infractions per km (track {track}, budget {budget}; mean over runs)\n",
            table_infractions(df, budget, track)]
    out.append("## Plots\n")
    for key, title in (("pareto", "DS against TFLOPs, Pareto front"), ("sweep", "DS against budget"),
                       ("complexity", "Predictor cost against T: window vs none (Table VI, measured)"),
                       ("kept", "Tokens each reducer kept, over the BEV of one frame")):
        if key in plot_files:
            out.append(f"**{title}.** {notes.get(key, '')}\n\n![{title}]({plot_files[key]})\n")
        elif key in notes:
            out.append(f"**{title}:** not drawn — {notes[key]}\n")
    failed = df[df["status"] != "ok"]
    if len(failed):
        out.append("## Failed cells\n")
        out.append(table(["cell", "attempts", "error"],
                         [[f"`{r.cell_id}`", fmt_num(r.attempts), str(r.error).replace("|", "\\|")[:300]]
                          for r in failed.itertuples()]))
    cost_bad = df[df["cost_status"] != "ok"].drop_duplicates(["reducer", "budget"])
    if len(cost_bad):
        out.append("## Cost not measured\n")
        out.append(table(["reducer", "budget", "status", "error"],
                         [[f"`{r.reducer}`", str(r.budget), str(r.cost_status),
                           str(r.cost_error or "").replace("|", "\\|")[:300]]
                          for r in cost_bad.itertuples()]))
    out += ["## Provenance\n", provenance(df)]
    return "\n".join(out)


def write_report(run_dir: Path, plots: bool = True, out: Path | None = None) -> Path:
    """Regenerate report.md (and, with `plots`, plots/*.png) from run_dir/results.csv."""
    from . import plots as plots_lib

    run_dir = Path(run_dir)
    df = load_frame(run_dir / "results.csv")
    out = Path(out) if out is not None else run_dir / "report.md"
    plot_files: dict[str, str] = {}
    notes: dict[str, str] = {}
    if df.empty:
        atomic_write_text(out, "# tokenbench report\n\nNo finished cells in results.csv yet.\n")
        return out
    if plots:
        plot_files, notes = plots_lib.write_plots(df, run_dir / "plots", main_budget(df), main_track(df))
        plot_files = {k: str(Path(v).relative_to(out.parent)) if Path(v).is_relative_to(out.parent)
                      else str(v) for k, v in plot_files.items()}
    else:
        notes = {"pareto": "plots disabled (--no-plots)"}
    atomic_write_text(out, render(df, run_dir, plot_files, notes))
    return out
