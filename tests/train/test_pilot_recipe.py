"""scripts/pilot_recipe.py: the whole pipeline under a changed recipe, into its own hashes, then driven."""

import json

import pytest

from tokenbench.profiles import get_profile
from tokenbench.train import ensure_trained
from tokenbench.train.hashes import encoder_hash
from tokenbench.train.recipe import Recipe, parse_overrides
from tokenbench.train.synthetic import write_synthetic_episodes


@pytest.fixture(scope="module")
def pilot(load_script):
    return load_script("pilot_recipe")


def test_parse_overrides_nests_dotted_keys_and_reads_json():
    assert parse_overrides(["seed=1", "encoder.steps=1600", "dagger.optim.lr=2e-3", "balance=sqrt"]) == {
        "seed": 1, "encoder": {"steps": 1600}, "dagger": {"optim": {"lr": 0.002}}, "balance": "sqrt"}
    for bad in (["seed"], ["=3"]):
        with pytest.raises(ValueError, match="expected KEY=VALUE"):
            parse_overrides(bad)


def test_the_pilot_profile_merges_into_the_recipe_and_refuses_no_change(pilot):
    base = get_profile("default")
    profile, overrides = pilot.pilot_profile("default", ["encoder.steps=1600"])
    assert overrides == {"encoder": {"steps": 1600}}
    assert profile.train == {"dagger": {"rounds": 2}, "encoder": {"steps": 1600}}  # the profile's own kept
    recipe = Recipe.for_profile(profile)
    assert recipe.encoder.steps == 1600 and recipe.encoder.batch == Recipe.for_profile(base).encoder.batch
    assert recipe.dagger.rounds == 2
    assert encoder_hash(profile, recipe) != encoder_hash(base, Recipe.for_profile(base))
    assert base.train == {"dagger": {"rounds": 2}}  # untouched
    with pytest.raises(SystemExit, match="at least one --set"):
        pilot.pilot_profile("default", [])
    with pytest.raises(SystemExit, match="leaves profile 'default'"):
        pilot.pilot_profile("default", ["encoder.steps=400"])
    with pytest.raises(SystemExit, match="unknown recipe field"):
        pilot.pilot_profile("default", ["encoder.stepz=4"])
    with pytest.raises(SystemExit, match="expected KEY=VALUE"):
        pilot.pilot_profile("default", ["seed"])


def test_a_smoke_pilot_trains_into_its_own_hashes_and_drives(pilot, tmp_path, capsys):
    data = write_synthetic_episodes(tmp_path / "train", episodes=4, steps=16)
    out = tmp_path / "pilot"
    argv = ["--profile", "smoke", "--data", str(data), "--out", str(out), "--set", "encoder.steps=6",
            "--no-progress"]
    assert pilot.main(["train", *argv, "--reducers", "all,random"]) == 0
    meta = json.loads((out / "encoder.json").read_text())
    assert meta["fit"]["steps"] == 6  # the smoke recipe's 4, overridden
    record = tmp_path / "drive.json"
    assert pilot.main(["drive", *argv, "--reducer", "random", "--track", "tiny", "--runs", "1",
                       "--routes", "t01", "--json", str(record)]) == 0
    assert "random@20 (pilot recipe {'encoder': {'steps': 6}}) tiny: DS" in capsys.readouterr().out
    saved = json.loads(record.read_text())
    assert saved["config"]["agent_config"]["pilot_recipe"] == {"encoder": {"steps": 6}}
    assert [r["route_id"] for r in saved["results"]] == ["t01"]
    assert "float16_rounded" not in saved["config"]["agent_config"]  # as shipped: the default
    record32 = tmp_path / "drive32.json"
    assert pilot.main(["drive", *argv, "--reducer", "random", "--track", "tiny", "--runs", "1",
                       "--routes", "t01", "--json", str(record32), "--float32"]) == 0
    assert json.loads(record32.read_text())["config"]["agent_config"]["float16_rounded"] is False

    # weights trained under the suite's recipe do not load as the pilot's, and the other way round
    suite = ensure_trained(get_profile("smoke"), ["all"], "finetune", data_dir=data,
                           weights_dir=tmp_path / "suite", progress=False)
    with pytest.raises(SystemExit, match="cannot load the pilot's all model"):
        pilot.main(["drive", *argv[:5], str(suite), *argv[6:], "--reducer", "all", "--track", "tiny"])
    with pytest.raises(SystemExit, match="drive needs --reducer and --track"):
        pilot.main(["drive", *argv])
