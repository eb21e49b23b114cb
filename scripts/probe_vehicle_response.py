"""Does the model respond to the other vehicles? A closed-loop counterfactual probe.

Session 19 inferred, from linear probes and a cell-coverage ablation, that the trained policy drives
mainly from the road and its own speed and gets little from the other vehicles. This isolates it. The
model drives a track (its own states, the episode unchanged); at every step
`tokenbench.sim.counterfactual.VehicleCounterfactualPolicy` also asks a second copy of the model fed
sensors rendered with every other vehicle hidden (its whole frame window vehicle-free), and the
privileged expert in the real and in the vehicle-free state. Per step, from each plan's 10 waypoints:

    v      planned speed: the last waypoint's forward distance / 2.5 s (m/s)
    y      the last waypoint's lateral offset (m, left +)
    response to traffic = v(free) - v(real): how much the vehicles slow the plan (expert: > 0 only
           where a leader, a yield or a held lane slows it); lateral: y(real) - y(free)

`drive` writes one resumable record per (reducer, track) (one entry per route, rewritten atomically;
a record of another config is refused). `table` summarises records:

    slows >= 2        steps where the traffic slows the expert's plan by at least 2 m/s: their mean
                      v of each plan and the model's share of the expert's response (mean response
                      model / mean response expert; 1 = as much as the expert, 0 = none)
    pre-collision     the last 3 s before each episode's vehicle collision, the same means (a share only
                      where the expert's mean response there is at least 0.25 m/s)
    traffic-free      steps where the traffic moves the expert's plan by under 0.25 m/s: the model's
                      mean |response| there (what the vehicles move it by when they need not)
    lateral           steps where the traffic moves the expert's 2.5-s waypoint sideways by >= 1 m
                      (holding a lane): the model's share of that shift, in the expert's direction

    python scripts/probe_vehicle_response.py drive --reducer all --track long --out DIR/all-long.json
        [--budget 120] [--routes l01,l02] [--seed 1] [--policy-seed 0] [--weights W]
    python scripts/probe_vehicle_response.py table DIR/*.json [--json summary.json]
        [--check-against reports/default-tracks]   # are the driven episodes that report's?

`--seed 1 --policy-seed 0` (the defaults) drive the episodes of run 1 of reports/default-tracks, whose
command was `tokenbench run ... --runs 3 --seed 0`: the probe only adds its questions to them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.atomic import atomic_write_bytes  # noqa: E402
from tokenbench.sim.spec import POLICY_HZ, WAYPOINT_DT, WAYPOINTS  # noqa: E402

FORMAT = "tokenbench-vehicle-response"
PLANS = ("learner", "learner_free", "expert", "expert_free")
HORIZON_S = WAYPOINTS * WAYPOINT_DT
SLOWS_MPS = 2.0
FREE_MPS = 0.25
LATERAL_M = 1.0
PRE_COLLISION_S = 3.0


# -- drive --------------------------------------------------------------------------------------------
def step_row(plans) -> dict:
    """One StepPlans -> {"step", "speed", "v": [4], "y": [4]} in PLANS order (rounded to mm / mm/s)."""
    wps = [np.asarray(getattr(plans, name), np.float64) for name in PLANS]
    return {"step": plans.step, "speed": round(plans.speed, 3),
            "v": [round(float(w[-1, 0]) / HORIZON_S, 3) for w in wps],
            "y": [round(float(w[-1, 1]), 3) for w in wps]}


def load_record(path: Path, config: dict) -> dict:
    if not path.exists():
        return {"format": FORMAT, "config": config, "routes": []}
    record = json.loads(path.read_text())
    if record.get("format") != FORMAT or record.get("config") != config:
        raise SystemExit(f"{path} holds another probe (config {record.get('config')}); this one is "
                         f"{config}. Choose another --out.")
    return record


def drive_probe(learner, learner_free, track: str, route_ids: list[str] | None, seed: int, out: Path,
                config: dict) -> None:
    """Drive `track`'s routes (or `route_ids`) at traffic seed offset `seed` with `learner`, asking
    `learner_free` (a second instance of the same model) on the vehicle-free sensors; one record entry per
    route in `out` (resumable; a record of another `config` is refused)."""
    from tokenbench.sim.counterfactual import VehicleCounterfactualPolicy
    from tokenbench.sim.episode import run_route
    from tokenbench.sim.tracks import load_track, select_routes

    routes = select_routes(load_track(track), route_ids, track)
    config = {**config, "routes": [r.id for r in routes]}
    record = load_record(out, config)
    done = {r["route_id"] for r in record["routes"]}
    policy = VehicleCounterfactualPolicy(learner, learner_free)
    bar = tqdm(routes, desc=f"{learner.name} {track}", unit="route", initial=len(done))
    for route in routes:
        if route.id in done:
            continue
        result = run_route(route, policy, seed_offset=seed)
        record["routes"].append({"route_id": route.id, "result": result.to_dict(),
                                 "steps": [step_row(p) for p in policy.log]})
        atomic_write_bytes(out, (json.dumps(record) + "\n").encode())
        bar.update(1)
        bar.set_postfix(ds=f"{result.ds:.0f}")
    bar.close()
    record["complete"] = True
    atomic_write_bytes(out, (json.dumps(record) + "\n").encode())


def drive(args: argparse.Namespace) -> None:
    from tokenbench.agent import build_model_policy
    from tokenbench.agent.policy import ModelPolicy

    torch.set_num_threads(args.threads)
    config = {"reducer": args.reducer, "budget": args.budget, "profile": args.profile,
              "weights": args.weights, "track": args.track, "seed": args.seed,
              "policy_seed": args.policy_seed}
    learner = build_model_policy(args.reducer, args.budget, profile=args.profile, weights=args.weights,
                                 seed=args.policy_seed)
    # the same model and seed: a stochastic reducer draws the same tokens for both copies each step
    learner_free = ModelPolicy(learner.model, seed=learner.seed, name=learner.name)
    drive_probe(learner, learner_free, args.track, args.routes.split(",") if args.routes else None,
                args.seed, args.out, config)


# -- table --------------------------------------------------------------------------------------------
def step_arrays(record: dict, scenarios: dict[str, str] | None = None) -> dict[str, np.ndarray]:
    """Every step of a record -> v, y [S, 4] (PLANS order), pre_collision [S] bool and scenario [S]
    (the route's scenario from `scenarios`, route id -> name; "" where not given)."""
    v, y, pre, scen = [], [], [], []
    window = int(round(PRE_COLLISION_S * POLICY_HZ))
    for route in record["routes"]:
        steps = route["steps"]
        result = route["result"]
        crashed = result["termination"] == "collision" and result["infractions"]["collision_vehicle"] > 0
        name = (scenarios or {}).get(route["route_id"], "")
        for i, s in enumerate(steps):
            v.append(s["v"])
            y.append(s["y"])
            pre.append(crashed and i >= len(steps) - window)
            scen.append(name)
    return {"v": np.asarray(v, np.float64).reshape(-1, 4), "y": np.asarray(y, np.float64).reshape(-1, 4),
            "pre_collision": np.asarray(pre, bool), "scenario": np.asarray(scen, dtype=object)}


def _means(v: np.ndarray, mask: np.ndarray) -> dict:
    """Mean planned speed of each plan, responses and the model's share, over the masked steps."""
    n = int(mask.sum())
    if n == 0:
        return {"steps": 0}
    m = v[mask].mean(0)
    resp_model, resp_expert = m[1] - m[0], m[3] - m[2]
    # a share of a response the expert barely has would be noise over a near-zero denominator
    share = resp_model / resp_expert if abs(resp_expert) >= FREE_MPS else float("nan")
    return {"steps": n, **{f"v_{name}": float(m[k]) for k, name in enumerate(PLANS)},
            "response_model": float(resp_model), "response_expert": float(resp_expert), "share": float(share)}


def summarise(record: dict, scenarios: dict[str, str] | None = None) -> dict:
    """One record's summary (module docstring); `scenarios` (route id -> scenario) adds "by_scenario"."""
    a = step_arrays(record, scenarios)
    v, y = a["v"], a["y"]
    resp_expert = v[:, 3] - v[:, 2]
    resp_model = v[:, 1] - v[:, 0]
    lat_expert = y[:, 2] - y[:, 3]
    lat_model = y[:, 0] - y[:, 1]
    lateral = np.abs(lat_expert) >= LATERAL_M
    free = np.abs(resp_expert) < FREE_MPS
    slope = float(np.polyfit(resp_expert, resp_model, 1)[0]) if len(v) > 2 and resp_expert.std() > 0 \
        else float("nan")
    cfg = record["config"]
    ds = [r["result"]["ds"] for r in record["routes"]]
    collisions = sum(r["result"]["infractions"]["collision_vehicle"] for r in record["routes"])
    return {
        "reducer": cfg["reducer"], "budget": cfg["budget"], "track": cfg["track"], "seed": cfg["seed"],
        "arm": cfg.get("arm", ""),  # a pilot's arm (scripts/pilot_vehicle_twins.py), "" otherwise
        "routes": len(record["routes"]), "ds": float(np.mean(ds)) if ds else float("nan"),
        "vehicle_collisions": int(collisions),
        "steps": len(v),
        "slows": _means(v, resp_expert >= SLOWS_MPS),
        "by_scenario": {name: _means(v, (resp_expert >= SLOWS_MPS) & (a["scenario"] == name))
                        for name in sorted(set(a["scenario"]) - {""})},
        "pre_collision": _means(v, a["pre_collision"]),
        "traffic_free": {"steps": int(free.sum()),
                         "model_abs_response": float(np.abs(resp_model[free]).mean()) if free.any() else
                         float("nan")},
        "slope": slope,
        "lateral": {"steps": int(lateral.sum()),
                    "expert_abs_shift": float(np.abs(lat_expert[lateral]).mean()) if lateral.any() else
                    float("nan"),
                    "share": float((lat_model[lateral] * np.sign(lat_expert[lateral])).mean()
                                   / np.abs(lat_expert[lateral]).mean()) if lateral.any() else float("nan")},
    }


def _f(x: float, nd: int = 1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def model_label(summary: dict) -> str:
    """"all", "random@120", or "all [twins]" for a pilot arm."""
    label = summary["reducer"] if summary["budget"] is None else f"{summary['reducer']}@{summary['budget']}"
    return f"{label} [{summary['arm']}]" if summary.get("arm") else label


def table(summaries: Sequence[dict]) -> str:
    lines = [
        "Planned speed (m/s, 2.5-s waypoint) of the model and the expert, on the real sensors / state and "
        "with the other vehicles hidden;",
        "share = the model's slow-down for the traffic / the expert's (1 = as much, 0 = none).",
        "",
        "| reducer | track | DS | steps | slows>=2: steps | expert real / free | model real / free | share "
        "| pre-collision: steps | expert real / free | model real / free | share | traffic-free: model "
        "abs resp | slope | lateral>=1 m: steps | share |",
        "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    for s in summaries:
        cells = [model_label(s), s["track"], _f(s["ds"]), str(s["steps"])]
        for group in ("slows", "pre_collision"):
            g = s[group]
            if g["steps"] == 0:
                cells += ["0", "-", "-", "-"]
                continue
            cells += [str(g["steps"]), f"{_f(g['v_expert'])} / {_f(g['v_expert_free'])}",
                      f"{_f(g['v_learner'])} / {_f(g['v_learner_free'])}", _f(g["share"], 2)]
        cells += [_f(s["traffic_free"]["model_abs_response"], 2), _f(s["slope"], 2),
                  str(s["lateral"]["steps"]), _f(s["lateral"]["share"], 2)]
        lines.append("| " + " | ".join(cells) + " |")
    names = sorted({name for s in summaries for name in s.get("by_scenario", {})})
    if names:
        lines += ["", "Steps where the traffic slows the expert by >= 2 m/s, by scenario: steps, expert "
                  "real / free, model real / free, share.", "",
                  "| reducer | track | " + " | ".join(names) + " |", "|---|---|" + "--:|" * len(names)]
        for s in summaries:
            cells = [model_label(s), s["track"]]
            for name in names:
                g = s.get("by_scenario", {}).get(name, {"steps": 0})
                cells.append("-" if g["steps"] == 0 else
                             f"{g['steps']}: {_f(g['v_expert'])} / {_f(g['v_expert_free'])}, "
                             f"{_f(g['v_learner'])} / {_f(g['v_learner_free'])}, {_f(g['share'], 2)}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def check_against(records: Sequence[dict], report: Path) -> list[str]:
    """Compare each record's episodes with the `tokenbench run` report's cell of the same reducer, track
    and run (run r = seed offset r): one line per record; any differing route is named."""
    cells = {}
    for line in (report / "cells.jsonl").read_text().splitlines():
        cell = json.loads(line)
        reducer, track, run = cell["cell_id"].split("/")
        cells[(reducer.split("@")[0], track, run)] = {r["route_id"]: r for r in cell["route_results"]}
    lines = []
    for record in records:
        cfg = record["config"]
        theirs = cells.get((cfg["reducer"], cfg["track"], f"run{cfg['seed']}"))
        if theirs is None:
            lines.append(f"{cfg['reducer']} {cfg['track']} seed {cfg['seed']}: no such cell in {report}")
            continue
        keys = ("ds", "steps", "termination")
        differ = [r["route_id"] for r in record["routes"]
                  if [r["result"][k] for k in keys] != [theirs.get(r["route_id"], {}).get(k) for k in keys]]
        lines.append(f"{cfg['reducer']} {cfg['track']} run{cfg['seed']}: {len(record['routes'])} episodes, "
                     + (f"differ: {', '.join(differ)}" if differ else "all equal (DS, steps, termination)"))
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("drive", help="drive one (reducer, track) with the counterfactual probe")
    d.add_argument("--reducer", default="all")
    d.add_argument("--budget", type=int, default=None)
    d.add_argument("--profile", default="default")
    d.add_argument("--weights", default=None, help="weights directory (default: the shipped ones)")
    d.add_argument("--track", default="long")
    d.add_argument("--routes", default=None, help="comma-separated route ids (default: all)")
    d.add_argument("--seed", type=int, default=1,
                   help="traffic seed offset (tokenbench run --seed 0's run r drives offset r; default 1)")
    d.add_argument("--policy-seed", type=int, default=0,
                   help="the model policy's seed (stochastic reducers' draws; tokenbench run's --seed)")
    d.add_argument("--threads", type=int, default=1)
    d.add_argument("--out", type=Path, required=True, help="resumable record (JSON)")
    t = sub.add_parser("table", help="summarise records")
    t.add_argument("records", type=Path, nargs="+")
    t.add_argument("--json", type=Path, default=None, help="also write the summaries here")
    t.add_argument("--check-against", type=Path, default=None, metavar="REPORT",
                   help="also compare the driven episodes with a `tokenbench run` report's cells")
    args = ap.parse_args(argv)
    if args.cmd == "drive":
        drive(args)
        return
    from tokenbench.sim.tracks import load_track

    summaries = []
    for path in args.records:
        record = json.loads(path.read_text())
        if record.get("format") != FORMAT:
            raise SystemExit(f"{path} is not a {FORMAT} record")
        scenarios = {r.id: r.scenario for r in load_track(record["config"]["track"])}
        summaries.append(summarise(record, scenarios))
    sys.stdout.write(table(summaries))
    if args.check_against:
        records = [json.loads(path.read_text()) for path in args.records]
        sys.stdout.write("\n" + "\n".join(check_against(records, args.check_against)) + "\n")
    if args.json:
        atomic_write_bytes(args.json, (json.dumps(summaries, indent=1) + "\n").encode())


if __name__ == "__main__":
    main()
