"""scripts/pilot_decision.py: the encoder-steps pilot's rule applied to drive records."""

import json
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def pd_script(load_script):
    return load_script("pilot_decision")


def cell(pd_script, tiny: float, short: float, long: float, complete: bool = True):
    return {t: pd_script.Cell([v - 1, v, v + 1], [80.0] * 3, [0.8] * 3, complete)
            for t, v in zip(pd_script.TRACKS, (tiny, short, long), strict=True)}


def test_adopts_only_above_the_margin_with_no_track_below_its_floor(pd_script):
    verdict, reasons = pd_script.decide(cell(pd_script, 70.0, 63.0, 55.0))  # m = 62.67: +4.05
    assert verdict == "worth adopting" and "m = 62.67" in reasons[0]
    verdict, _ = pd_script.decide(cell(pd_script, 70.0, 62.0, 55.0))  # m = 62.33: +3.71, inside
    assert verdict == "measured, not adopted"
    # a mean above the margin that gets there by one track while another falls below its floor
    verdict, reasons = pd_script.decide(cell(pd_script, 90.0, 49.0, 50.0))  # short floor 48.1: fine
    assert verdict == "worth adopting"
    verdict, reasons = pd_script.decide(cell(pd_script, 95.0, 47.0, 47.0))  # short 47 < 48.1
    assert verdict == "measured, not adopted" and "below their floor: short" in reasons[-1]


def test_harmful_below_the_margin_and_no_decision_when_a_cell_is_missing(pd_script):
    assert pd_script.decide(cell(pd_script, 60.0, 52.0, 52.0))[0] == "harmful"  # m = 54.67
    cells = cell(pd_script, 70.0, 63.0, 55.0)
    del cells["long"]
    verdict, reasons = pd_script.decide(cells)
    assert verdict == "no decision" and "long" in reasons[0]
    verdict, _ = pd_script.decide(cell(pd_script, 70.0, 63.0, 55.0, complete=False))
    assert verdict == "no decision"


def test_read_cell_takes_run_means_and_refuses_another_format(pd_script, tmp_path: Path):
    path = tmp_path / "all-tiny.json"
    runs = [{"ds": 50.0, "rc": 70.0, "is": 0.7}, {"ds": 60.0, "rc": 80.0, "is": 0.8}]
    episodes = [{"termination": e} for e in ("collision", "route_completed", "collision")]
    path.write_text(json.dumps({"format": "tokenbench-drive", "complete": True, "results": episodes,
                                "summary": {"per_run": runs}}))
    c = pd_script.read_cell(path)
    assert c.ds == [50.0, 60.0] and c.rc == [70.0, 80.0] and c.complete
    assert pd_script.fmt_ends(c) == "1 / 2 / 0"
    path.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="not a tokenbench drive record"):
        pd_script.read_cell(path)


def test_the_reference_recomputed_from_the_replicates_matches_the_rule(pd_script):
    root = Path(__file__).resolve().parents[2] / "reports" / "default-replicates" / "results.csv"
    mean, std, per_track = pd_script.reference_from_records(root)
    assert abs(mean - pd_script.RULE_MEAN) < 0.05 and abs(std - pd_script.RULE_STD) < 0.05
    for track, (ref, ref_std) in pd_script.RULE_TRACKS.items():
        assert abs(per_track[track][0] - ref) < 0.05 and abs(per_track[track][1] - ref_std) < 0.05


def test_the_report_shows_an_unfinished_record_and_takes_no_decision(pd_script, tmp_path: Path):
    root = Path(__file__).resolve().parents[2] / "reports"
    (tmp_path / "all-tiny.json").write_text(json.dumps({"format": "tokenbench-drive", "complete": False,
                                                        "results": []}))  # a drive just begun
    text = pd_script.report(tmp_path, root / "default-replicates", root / "default-tracks")
    assert "| all | tiny | - (unfinished) | - | - | 67.0 ± 5.2 | -, 23 / 11 / 14 |" in text
    assert "decision: no decision" in text
