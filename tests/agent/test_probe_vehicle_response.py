"""scripts/probe_vehicle_response.py: the counterfactual drive's record and its summary."""

import json
import math

import numpy as np
import pytest

from tokenbench.profiles import get_profile
from tokenbench.sim.counterfactual import StepPlans
from tokenbench.sim.tracks import load_track
from tokenbench.train import ensure_trained
from tokenbench.train.synthetic import write_synthetic_episodes

SMOKE = get_profile("smoke")


@pytest.fixture(scope="module")
def probe(load_script):
    return load_script("probe_vehicle_response")


def plans(step, v, y=(0.0, 0.0, 0.0, 0.0)):
    """StepPlans whose four plans drive straight at the speeds v (PLANS order), ending at lateral y."""
    wps = []
    for speed, lat in zip(v, y):
        wp = np.zeros((10, 2), np.float32)
        wp[:, 0] = speed * 0.25 * np.arange(1, 11)
        wp[-1, 1] = lat
        wps.append(wp)
    return StepPlans(step, 10.0, *wps)


def record(routes):
    return {"format": "tokenbench-vehicle-response",
            "config": {"reducer": "all", "budget": None, "track": "tiny", "seed": 1},
            "routes": routes}


def route(rid, rows, termination="route_completed", vehicle_collisions=0, ds=50.0):
    return {"route_id": rid, "steps": rows,
            "result": {"ds": ds, "termination": termination,
                       "infractions": {"collision_vehicle": vehicle_collisions}}}


def test_step_row_reads_the_last_waypoint(probe):
    row = probe.step_row(plans(3, (10.0, 12.0, 8.0, 14.0), y=(1.0, 0.5, -2.0, 0.0)))
    assert row == {"step": 3, "speed": 10.0, "v": [10.0, 12.0, 8.0, 14.0], "y": [1.0, 0.5, -2.0, 0.0]}


def test_summary_groups_and_shares(probe):
    slowed = probe.step_row(plans(0, (10.0, 11.0, 8.0, 12.0)))  # expert slowed by 4, model by 1
    free = probe.step_row(plans(1, (12.0, 12.5, 12.0, 12.0)))  # traffic does not move the expert
    held = probe.step_row(plans(2, (12.0, 12.0, 12.0, 12.0), y=(0.5, 0.0, -2.0, 0.0)))  # expert holds
    crash = [probe.step_row(plans(i, (9.0, 9.0, 6.0, 9.0))) for i in range(40)]
    s = probe.summarise(record([route("a", [slowed, free, held]),
                                route("b", crash, termination="collision", vehicle_collisions=1, ds=20.0)]))
    assert s["routes"] == 2 and s["steps"] == 43 and s["ds"] == 35.0 and s["vehicle_collisions"] == 1
    slows = s["slows"]
    assert slows["steps"] == 41  # the slowed step and all 40 crash-route steps (expert slowed by 3)
    assert slows["response_expert"] == pytest.approx((4 + 40 * 3) / 41)
    assert slows["response_model"] == pytest.approx(1 / 41)
    pre = s["pre_collision"]
    assert pre["steps"] == 30  # the last 3 s at 10 Hz before the collision
    assert (pre["v_expert"], pre["v_expert_free"], pre["v_learner"], pre["share"]) == (6.0, 9.0, 9.0, 0.0)
    assert s["traffic_free"] == {"steps": 2, "model_abs_response": 0.25}
    # the expert's shift is -2 m; the model moved 0.5 m the other way: share -0.25
    assert s["lateral"] == {"steps": 1, "expert_abs_shift": 2.0, "share": -0.25}
    text = probe.table([s])
    assert "| all | tiny | 35.0 | 43 | 41 |" in text
    assert "by_scenario" in s and s["by_scenario"] == {}  # no scenarios given
    by = probe.summarise(record([route("a", [slowed, free, held]),
                                 route("b", crash, termination="collision", vehicle_collisions=1)]),
                         {"a": "freeway", "b": "intersection"})["by_scenario"]
    assert by["freeway"]["steps"] == 1 and by["freeway"]["share"] == pytest.approx(0.25)
    assert by["intersection"]["steps"] == 40 and by["intersection"]["share"] == 0.0


def test_an_empty_group_is_reported_as_none(probe):
    s = probe.summarise(record([route("a", [probe.step_row(plans(0, (10.0, 10.0, 10.0, 10.0)))] * 3)]))
    assert s["slows"] == {"steps": 0} and s["pre_collision"] == {"steps": 0}
    assert math.isnan(s["slope"]) and math.isnan(s["lateral"]["share"])
    assert "| 0 | - | - | - |" in probe.table([s])


def test_drive_writes_resumes_and_refuses_another_config(probe, tmp_path):
    data = write_synthetic_episodes(tmp_path / "data", episodes=4, steps=16)
    weights = ensure_trained(SMOKE, ["all"], "finetune", data_dir=data, weights_dir=tmp_path / "w",
                             progress=False)
    rid = min(load_track("tiny"), key=lambda r: r.length_m).id
    out = tmp_path / "rec.json"
    args = ["drive", "--reducer", "all", "--profile", "smoke", "--weights", str(weights), "--track", "tiny",
            "--routes", rid, "--out", str(out)]
    probe.main(args)
    rec = json.loads(out.read_text())
    assert rec["complete"] and [r["route_id"] for r in rec["routes"]] == [rid]
    steps = rec["routes"][0]["steps"]
    assert len(steps) == rec["routes"][0]["result"]["steps"] > 0
    assert all(len(s["v"]) == 4 and len(s["y"]) == 4 for s in steps)
    before = out.read_text()
    probe.main(args)  # finished: nothing is driven again
    assert json.loads(out.read_text())["routes"] == json.loads(before)["routes"]
    with pytest.raises(SystemExit, match="another probe"):
        probe.main(args[:-2] + ["--seed", "2", "--out", str(out)])
    summary = tmp_path / "s.json"
    probe.main(["table", str(out), "--json", str(summary)])
    assert json.loads(summary.read_text())[0]["routes"] == 1
    armed = record([])
    armed["config"] = {**armed["config"], "arm": "twins"}
    assert "| all [twins] | tiny |" in probe.table([probe.summarise(armed)])


def test_no_share_of_a_response_the_expert_barely_has(probe):
    crash = [probe.step_row(plans(i, (9.0, 9.5, 6.0, 6.1))) for i in range(30)]  # expert: 0.1 m/s
    s = probe.summarise(record([route("b", crash, termination="collision", vehicle_collisions=1)]))
    assert s["pre_collision"]["steps"] == 30 and math.isnan(s["pre_collision"]["share"])
    assert s["pre_collision"]["response_model"] == pytest.approx(0.5)


def test_check_against_a_run_report(probe, tmp_path):
    def result(ds, steps=50, termination="collision"):
        return {"ds": ds, "steps": steps, "termination": termination}

    cell = {"cell_id": "all@600/tiny/run1", "route_results": [{"route_id": "a", **result(40.0)},
                                                             {"route_id": "b", **result(60.0)}]}
    (tmp_path / "cells.jsonl").write_text(json.dumps(cell) + "\n")
    same = record([{"route_id": "a", "steps": [], "result": result(40.0)},
                   {"route_id": "b", "steps": [], "result": result(60.0)}])
    other = record([{"route_id": "a", "steps": [], "result": result(40.0)},
                    {"route_id": "b", "steps": [], "result": result(60.0, steps=51)}])
    missing = record([])
    missing["config"] = {**missing["config"], "seed": 2}
    lines = probe.check_against([same, other, missing], tmp_path)
    assert lines[0] == "all tiny run1: 2 episodes, all equal (DS, steps, termination)"
    assert lines[1] == "all tiny run1: 2 episodes, differ: b"
    assert "no such cell" in lines[2]
