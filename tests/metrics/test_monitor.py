"""RouteMonitor on hand-made fact sequences: known RC, IS, DS and terminations."""

import pytest

from tokenbench.metrics import MetricRules, RouteMonitor, StepFacts, mean_std, summarize, summarize_runs
from tokenbench.metrics.monitor import RouteResult

DT = 0.1


def facts(t, s, *, speed=10.0, driven=1.0, on_road=True, wrong=False, in_lanes=True, dev=0.0, col=None):
    return StepFacts(t=t, s=s, lateral=0.0, speed=speed, driven_m=driven, on_road=on_road, wrong_way=wrong,
                     in_route_lanes=in_lanes, deviation_m=dev, collision=col)


def drive(monitor, seq):
    for f in seq:
        monitor.update(f, DT)
        if monitor.done:
            break
    return monitor


def test_clean_completion_scores_100():
    m = drive(RouteMonitor(100.0, timeout_s=60.0), [facts(0.1 * (i + 1), float(i + 1)) for i in range(120)])
    assert m.termination == "route_completed"
    assert (m.rc, m.is_, m.ds) == (100.0, 1.0, 100.0)
    assert m.steps == 99  # within 1 m of the end


def test_vehicle_collision_halfway():
    seq = [facts(0.1 * (i + 1), float(i + 1)) for i in range(49)] + [facts(5.0, 50.0, col="vehicle")]
    m = drive(RouteMonitor(100.0, timeout_s=60.0), seq)
    assert m.termination == "collision"
    assert m.rc == pytest.approx(50.0)
    assert m.is_ == pytest.approx(0.60)
    assert m.ds == pytest.approx(30.0)


def test_static_collision_penalty():
    m = drive(RouteMonitor(100.0, timeout_s=60.0), [facts(0.1, 1.0), facts(0.2, 2.0, col="static")])
    assert m.is_ == pytest.approx(0.65)


def test_off_road_counts_per_entry_and_discounts_progress():
    seq = []
    s = 0.0
    for i in range(100):
        s += 1.0
        off = 20 <= i < 30 or 60 <= i < 70  # two separate excursions, 10 m each
        seq.append(facts(0.1 * (i + 1), s, on_road=not off))
    m = drive(RouteMonitor(200.0, timeout_s=60.0), seq)
    assert m.counts["off_road"] == 2
    assert m.is_ == pytest.approx(0.8 ** 2)
    assert m.rc == pytest.approx(100.0 * (100 - 20) / 200.0)


def test_wrong_way_penalty_and_discount():
    seq = [facts(0.1 * (i + 1), float(i + 1), wrong=10 <= i < 20) for i in range(40)]
    m = drive(RouteMonitor(100.0, timeout_s=60.0), seq)
    assert m.counts["wrong_way"] == 1
    assert m.is_ == pytest.approx(0.7)
    assert m.rc == pytest.approx(30.0)


def test_outside_route_lanes_fraction():
    seq = [facts(0.1 * (i + 1), float(i + 1), in_lanes=not 10 <= i < 35) for i in range(100)]
    m = drive(RouteMonitor(100.0, timeout_s=60.0), seq)
    assert m.counts["outside_route_lanes"] == 1
    assert m.is_ == pytest.approx(1.0 - 25.0 / 100.0)
    assert m.ds == pytest.approx(75.0)


def test_blocked_after_15_s_standstill():
    seq = [facts(0.1 * (i + 1), float(i + 1)) for i in range(10)]
    seq += [facts(1.0 + 0.1 * (i + 1), 10.0, speed=0.0, driven=0.0) for i in range(200)]
    m = drive(RouteMonitor(100.0, timeout_s=600.0), seq)
    assert m.termination == "blocked"
    assert m.steps == 10 + 150
    assert m.rc == pytest.approx(10.0)
    assert m.is_ == pytest.approx(0.7)


def test_timeout_and_deviation_end_without_penalty():
    slow = [facts(0.1 * (i + 1), 0.1 * (i + 1), speed=1.0, driven=0.1) for i in range(400)]
    m = drive(RouteMonitor(100.0, timeout_s=20.0), slow)
    assert m.termination == "timeout" and m.is_ == 1.0
    assert m.rc == pytest.approx(20.0, abs=0.2)
    lost = [facts(0.1, 1.0), facts(0.2, 2.0, dev=7.0)]
    m = drive(RouteMonitor(100.0, timeout_s=20.0), lost)
    assert m.termination == "route_deviation" and m.is_ == 1.0


def test_progress_is_monotone_and_bounded_by_distance_driven():
    seq = [facts(0.1, 5.0, driven=5.0), facts(0.2, 3.0), facts(0.3, 60.0, driven=1.0)]  # back, then a jump
    m = drive(RouteMonitor(100.0, timeout_s=60.0), seq)
    assert m.s_max == pytest.approx(5.0 + 1.5)
    assert m.rc == pytest.approx(6.5)


def test_completion_needs_the_road():
    m = drive(RouteMonitor(10.0, timeout_s=60.0), [facts(0.1 * (i + 1), float(i + 1), on_road=False)
                                                   for i in range(12)])
    assert not m.done


def test_penalties_are_configurable_and_update_after_end_is_refused():
    rules = MetricRules(penalties={"collision_vehicle": 0.5})
    m = drive(RouteMonitor(100.0, 60.0, rules), [facts(0.1, 1.0, col="vehicle")])
    assert m.is_ == pytest.approx(0.5)
    with pytest.raises(RuntimeError):
        m.update(facts(0.2, 2.0), DT)
    with pytest.raises(ValueError):
        RouteMonitor(0.0, 10.0)


def _result(ds, rc, is_, km=0.1, collisions=0, rid="r"):
    return RouteResult(route_id=rid, track="tiny", seed=0, traffic_seed=1, ds=ds, rc=rc, is_=is_,
                       infractions={"collision_vehicle": collisions}, outside_route_lanes_m=0.0, km_driven=km,
                       steps=10, duration_s=1.0, termination="collision" if collisions else "route_completed",
                       route_length_m=100.0)


def test_aggregates_mean_ds_is_not_mean_rc_times_mean_is():
    results = [_result(100.0, 100.0, 1.0), _result(10.0, 20.0, 0.5, collisions=1, km=0.02)]
    s = summarize(results)
    assert s["ds"] == pytest.approx(55.0)
    assert s["rc"] * s["is"] == pytest.approx(60.0 * 0.75)
    assert s["infractions_per_km"]["collision_vehicle"] == pytest.approx(1 / 0.12)
    assert s["terminations"] == {"collision": 1, "route_completed": 1}
    assert RouteResult.from_dict(results[0].to_dict()) == results[0]


def test_mean_and_std_over_runs():
    runs = [[_result(80.0, 80.0, 1.0)], [_result(60.0, 60.0, 1.0)], [_result(70.0, 70.0, 1.0)]]
    s = summarize_runs(runs)
    assert s["ds"]["mean"] == pytest.approx(70.0)
    assert s["ds"]["std"] == pytest.approx(10.0)
    assert summarize_runs(runs[:1])["ds"]["std"] == 0.0
    with pytest.raises(ValueError):
        summarize([])


def test_mean_std_is_the_sample_std_over_runs():
    assert mean_std([65.3, 70.06, 64.83]) == pytest.approx({"mean": 66.73, "std": 2.8934}, abs=1e-3)
    assert mean_std([5.0]) == {"mean": 5.0, "std": 0.0}
    with pytest.raises(ValueError, match="no values"):
        mean_std([])
