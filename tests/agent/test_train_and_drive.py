"""End to end on the real simulator: collect (stage 0) -> train every stage (smoke) -> drive a route."""

import dataclasses

from tokenbench.agent import build_model_policy
from tokenbench.profiles import get_profile
from tokenbench.sim.episode import run_route
from tokenbench.sim.tracks import load_track
from tokenbench.train import ensure_trained
from tokenbench.train.collect import episode_dirs

SMOKE = get_profile("smoke")
TINY_DATA = {
    **SMOKE.train,
    "data": {"tracks": ["tiny"], "episodes": 2, "heldout_every": 2, "sample_stride": 2},
}


def test_collect_train_and_drive_a_route(tmp_path):
    profile = dataclasses.replace(SMOKE, train=TINY_DATA)
    weights = ensure_trained(
        profile,
        ["all", "storm"],
        "finetune",
        data_dir=tmp_path / "data",
        weights_dir=tmp_path / "w",
        progress=False,
    )
    dirs = episode_dirs(tmp_path / "data")
    assert [d.name for d in dirs] == ["tiny"]  # stage 0 collected with the simulator's collector
    route = min(load_track("tiny"), key=lambda r: r.length_m)
    policy = build_model_policy("storm", profile.budget, profile=profile, weights=weights)
    result = run_route(route, policy)
    assert result.steps > 0 and 0.0 <= result.ds <= 100.0 and result.agent
