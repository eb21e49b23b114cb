"""scripts/pilot_vehicle_twins.py on the smoke profile: collect twins, train both arms, drive, probe."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from tokenbench.profiles import get_profile
from tokenbench.sim.dataset import load_episodes, read_manifest
from tokenbench.train import ensure_trained
from tokenbench.train.synthetic import write_synthetic_episodes


@pytest.fixture(scope="module")
def pilot(load_script):
    return load_script("pilot_vehicle_twins")


def test_collect_train_drive_and_probe(pilot, tmp_path, capsys):
    data = write_synthetic_episodes(tmp_path / "data", episodes=4, steps=16)
    weights = ensure_trained(get_profile("smoke"), ["all"], "finetune", data_dir=data,
                             weights_dir=tmp_path / "w", progress=False)
    out = tmp_path / "out"
    common = ["--profile", "smoke", "--weights", str(weights), "--out", str(out)]
    pilot.main(["collect", *common])
    real, free = pilot.data_dirs(out, "real"), pilot.data_dirs(out, "free")
    assert [d.name for d in real] == [d.name for d in free] == ["tiny"]  # the smoke recipe's one track
    r, f = load_episodes(real[0])[0], load_episodes(free[0])[0]
    assert read_manifest(real[0]).config_hash != read_manifest(free[0]).config_hash
    assert r.steps == f.steps and r.meta["id"] == f.meta["id"]  # a twin keeps its original's id
    assert r.arrays["bev"][:, 0].any() and not f.arrays["bev"][:, 0].any()  # vehicles gone ...
    assert np.array_equal(r.arrays["bev"][:, 1:], f.arrays["bev"][:, 1:])  # ... the road kept
    for name in ("speed", "action", "pose", "instruction_index"):
        assert np.array_equal(r.arrays[name], f.arrays[name])  # one state sequence
    pilot.main(["collect", *common])  # complete: nothing is added
    assert len(read_manifest(real[0]).episodes) == len(read_manifest(free[0]).episodes) == 1

    with pytest.raises(SystemExit, match="needs --arm"):
        pilot.main(["train", *common])
    for arm in ("control", "twins"):
        pilot.main(["train", *common, "--arm", arm, "--steps", "2", "--threads", "1"])
    meta = {arm: json.loads((out / f"arm-{arm}.json").read_text()) for arm in ("control", "twins")}
    assert int(meta["twins"]["samples"]) == 2 * int(meta["control"]["samples"])  # every sample's twin
    before = (out / "arm-twins.safetensors").read_bytes()
    pilot.main(["train", *common, "--arm", "twins", "--steps", "2"])  # finished: kept as it is
    assert (out / "arm-twins.safetensors").read_bytes() == before

    route = "t09"
    pilot.main(["drive", *common, "--arm", "twins", "--track", "tiny", "--runs", "1", "--routes", route,
                "--json", str(tmp_path / "drive.json")])
    record = json.loads((tmp_path / "drive.json").read_text())
    assert record["complete"] and [x["route_id"] for x in record["results"]] == [route]
    pilot.main(["probe", *common, "--arm", "control", "--track", "tiny", "--routes", route,
                "--json", str(tmp_path / "probe.json")])
    probe = json.loads((tmp_path / "probe.json").read_text())
    assert probe["config"]["arm"] == "control" and len(probe["routes"][0]["steps"]) > 0

    pilot.main(["pairs", *common, "--arm", "shipped", "--every", "1", "--threads", "1"])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["arm"] == "shipped" and row["pairs"] == int(meta["control"]["samples"])
    assert row["pair_r2"] is None or row["pair_r2"] <= 1.0  # None (nan) where the labels do not differ
    with pytest.raises(SystemExit, match="no episode at --offset 1"):  # the one episode is index 0
        pilot.main(["pairs", *common, "--arm", "twins", "--every", "2", "--offset", "1"])
    with pytest.raises(SystemExit, match="every must be >= 2"):
        pilot.main(["train", *common, "--arm", "fit", "--every", "1"])
    with pytest.raises(SystemExit, match="no episode is left"):  # fit holds out index 0, the only one
        pilot.main(["train", *common, "--arm", "fit", "--every", "2", "--steps", "2", "--threads", "1"])
    with pytest.raises(SystemExit, match="pairs only"):
        pilot.main(["drive", *common, "--arm", "shipped"])


def test_an_arm_from_other_source_weights_is_refused(pilot, tmp_path):
    weights = tmp_path / "w"
    (weights / "proxy").mkdir(parents=True)
    (weights / "proxy" / "all-token.json").write_text(json.dumps({"config_hash": "abc"}))
    out = tmp_path / "out"
    out.mkdir()
    save_file({"x": torch.zeros(1)}, str(out / "arm-control.safetensors"), metadata={"source_all_token": "z"})
    with pytest.raises(SystemExit, match="another all-token model"):
        pilot.main(["drive", "--weights", str(weights), "--out", str(out), "--arm", "control"])


def test_fit_holds_out_what_pairs_reads_at_offset_0(pilot):
    episodes = list(range(10))
    assert pilot.held_in(episodes, 4) == [1, 2, 3, 5, 6, 7, 9]
    assert not set(pilot.held_in(episodes, 4)) & set(episodes[0::4])  # disjoint from `pairs --offset 0`
