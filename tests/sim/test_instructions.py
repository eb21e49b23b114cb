"""Instruction bank, navigator (misleading commands, notices) and the tokenizer corpus."""

import numpy as np
import pytest

from tokenbench.sim.instructions import (
    MISLEADING_STEPS,
    InstructionBankError,
    Navigator,
    _parse_bank,
    all_instruction_texts,
    load_bank,
    navigation_kinds,
    notice_kinds,
)
from tokenbench.sim.route import InstructionEvent
from tokenbench.sim.tracks import load_track
from tokenbench.sim.world import planned_route


def test_bank_has_the_langauto_classes_with_paraphrases():
    bank = load_bank()
    for kind in ("follow_lane", "change_lane_left", "change_lane_right", "turn_left", "turn_right",
                 "go_straight", "roundabout_exit_1", "roundabout_exit_2", "roundabout_exit_3", "take_exit",
                 "merge"):
        assert kind in navigation_kinds()
    assert set(notice_kinds()) == {"notice_braking_ahead", "notice_merging_right"}
    assert all(len(c.texts) >= 4 for c in bank.values())


def test_all_instruction_texts_fills_placeholders():
    texts = all_instruction_texts()
    assert len(texts) == len(set(texts)) and texts == sorted(texts)
    assert not any("{" in t for t in texts)
    assert "In 120 meters, turn left at the intersection." in texts
    assert "Follow the lane." in texts and "Watch out, a car is merging from the right." in texts


def _navigator(route, seed, p=0.2):
    plan = planned_route(route).plan
    return Navigator(route.instructions, plan, np.random.default_rng(seed), misleading_probability=p), plan


def test_navigator_follows_the_route_and_is_deterministic():
    route = {r.id: r for r in load_track("short")}["s15"]  # freeway: lane change, exit
    shown = []
    for p in (0.0, 0.0):
        nav, plan = _navigator(route, 3, p)
        shown.append([nav.update(s, step).kind for step, s in enumerate(np.arange(0, route.length_m, 2.0))])
    assert shown[0] == shown[1]
    kinds = [k for i, k in enumerate(shown[0]) if i == 0 or k != shown[0][i - 1]]
    assert kinds == [e.kind for e in route.instructions]


def test_misleading_commands_are_infeasible_and_held_20_steps():
    route = {r.id: r for r in load_track("tiny")}["t01"]  # intersection, one lane each way
    nav, plan = _navigator(route, 0, p=1.0)
    first = nav.update(0.0, 0)
    assert first.misleading
    assert first.kind in ("change_lane_left", "change_lane_right", "roundabout_exit_1", "roundabout_exit_2",
                          "roundabout_exit_3", "take_exit", "merge")
    assert nav.infeasible(first.kind, 0.0)
    held = [nav.update(0.5 * k, k) for k in range(1, MISLEADING_STEPS + 2)]
    assert all(h.misleading for h in held[:MISLEADING_STEPS - 1])
    assert held[-1].kind == "turn_left" and not held[-1].misleading


def test_misleading_rate_is_about_one_in_five():
    route = {r.id: r for r in load_track("long")}["l07"]
    hits = total = 0
    for seed in range(150):
        nav, _ = _navigator(route, seed)
        shown_before = None
        for step, s in enumerate(np.arange(0.0, route.length_m, 1.0)):
            shown = nav.update(float(s), step)
            if shown.misleading and not shown_before:
                hits += 1
            shown_before = shown.misleading
        total += len(route.instructions)
    assert 0.14 < hits / total < 0.26


def test_lane_change_feasibility_uses_the_lanes():
    route = {r.id: r for r in load_track("tiny")}["t12"]  # 3 lanes, starts in the middle, goes left
    nav, plan = _navigator(route, 0)
    assert not nav.infeasible("change_lane_left", 0.0)
    assert nav.infeasible("change_lane_left", 120.0)  # in lane 0 now
    assert not nav.infeasible("change_lane_right", 120.0)
    assert nav.infeasible("turn_left", 50.0) and nav.infeasible("take_exit", 50.0)


def test_notices_are_appended_then_expire():
    route = {r.id: r for r in load_track("tiny")}["t15"]
    nav, _ = _navigator(route, 0, p=0.0)
    a = nav.update(0.0, 0, notice_kind="notice_merging_right")
    notices = load_bank()["notice_merging_right"].texts
    assert a.notice == "notice_merging_right"
    assert any(a.text.endswith(" " + n) for n in notices)
    assert not any(n in nav.update(30.0, 25).text for n in notices)  # expired after 20 steps


def test_unknown_class_and_malformed_bank(tmp_path):
    route = load_track("tiny")[0]
    with pytest.raises(ValueError, match="unknown instruction classes"):
        Navigator([InstructionEvent("sing", 0.0)], planned_route(route).plan, np.random.default_rng(0))
    bad = tmp_path / "bank.toml"
    bad.write_text('format_version = 1\n[classes.x]\ngroup = "navigation"\ntexts = ["a", "b"]\n')
    with pytest.raises(InstructionBankError, match=f"{bad}.*at least 4"):
        _parse_bank(bad)
