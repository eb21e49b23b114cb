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


def test_a_lane_change_is_kept_until_done():
    """t12 changes one lane left (path transition 10-60 m; "follow the lane" at 80 m). An ego still a lane
    to the right (lateral +4 m) keeps the lane change's own words, until back within 1 m of the lane."""
    route = {r.id: r for r in load_track("tiny")}["t12"]
    nav, _ = _navigator(route, 0, p=0.0)
    first = nav.update(0.0, 0)
    assert first.kind == "change_lane_left" and not first.correction
    kept = nav.update(85.0, 1, lateral=4.0)
    assert (kept.kind, kept.text, kept.correction) == ("change_lane_left", first.text, True)
    assert nav.update(90.0, 2, lateral=1.5).text == first.text  # not back in the lane yet (hysteresis)
    done = nav.update(95.0, 3, lateral=0.5)
    assert done.kind == "follow_lane" and not done.correction
    assert nav.update(100.0, 4, lateral=1.5).kind == "follow_lane"  # within half a lane: no new command
    drift = nav.update(105.0, 5, lateral=-2.5)  # now a lane to the left of the route lane... there is none
    assert drift.kind == "follow_lane"  # lane 0 has no lane on its left: off the road, not in a lane
    # the same ego on time in its lane is simply told to follow it
    nav2, _ = _navigator(route, 0, p=0.0)
    nav2.update(0.0, 0)
    assert nav2.update(85.0, 1, lateral=0.3).kind == "follow_lane"


def test_a_drift_into_another_lane_gets_a_fresh_lane_change_back():
    route = {r.id: r for r in load_track("short")}["s15"]  # 3 lanes, starts in the middle one
    nav, _ = _navigator(route, 1, p=0.0)
    assert nav.update(0.0, 0).kind == "follow_lane"
    back = nav.update(20.0, 1, lateral=-3.0)  # a lane to the left of the route's: change right
    assert back.kind == "change_lane_right" and back.correction
    assert back.text in load_bank()["change_lane_right"].texts
    assert nav.update(25.0, 2, lateral=-1.2).text == back.text
    assert nav.update(30.0, 3, lateral=-0.2).kind == "follow_lane"


def test_a_kept_lane_change_hides_the_event_without_a_misleading_roll():
    route = {r.id: r for r in load_track("tiny")}["t12"]
    nav, _ = _navigator(route, 0, p=1.0)  # every *change* of instruction would be misleading
    nav.update(0.0, 0)
    for k in range(1, MISLEADING_STEPS + 2):
        nav.update(0.5 * k, k)  # the first instruction's misleading command runs out
    kept = nav.update(85.0, 30, lateral=4.0)
    assert kept.kind == "change_lane_left" and not kept.misleading
    assert nav.update(95.0, 31, lateral=0.0).misleading  # the route's "follow the lane" shows: a change


def test_no_lane_corrections_off_the_freeway():
    route = {r.id: r for r in load_track("tiny")}["t01"]  # intersection
    nav, _ = _navigator(route, 0, p=0.0)
    nav.update(0.0, 0)
    assert not nav.update(10.0, 1, lateral=4.0).correction


class _LaneKeeper:
    """Drives along whatever lane it is in at 15 m/s: never makes the route's lane changes."""

    privileged = True
    name = "lane-keeper"

    def reset(self, route, episode_seed: int = 0) -> None:
        pass

    def act(self, obs):
        from tokenbench.sim.expert import to_ego_frame
        from tokenbench.sim.spec import WAYPOINT_DT, WAYPOINTS

        ego = obs.privileged.ego
        s, _ = ego.lane.local_coordinates(ego.position)
        ahead = [ego.lane.position(s + 15.0 * WAYPOINT_DT * k, 0.0) for k in range(1, WAYPOINTS + 1)]
        return to_ego_frame(np.asarray(ahead), np.asarray(ego.position, float), float(ego.heading))


def test_in_closed_loop_an_ego_that_misses_its_lane_change_is_still_told_to_make_it(monkeypatch):
    from tokenbench.sim.episode import run_route

    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    route = {r.id: r for r in load_track("tiny")}["t12"]  # change left at 0 m, "follow the lane" at 80
    _, episode = run_route(route, _LaneKeeper(), record=True)
    info, shown = episode.meta["instruction_info"], episode.arrays["instruction_index"]
    kinds = [info[i]["kind"] for i in shown]
    x = episode.arrays["pose"][:, 0]
    late = [k for k, xi in zip(kinds, x) if xi > 20.0 + 85.0]  # past the route's "follow the lane"
    assert late and all(k == "change_lane_left" for k in late)
