"""Stage 0: which collections a recipe makes, how a data directory is filled, and the data hash."""

import dataclasses
import json

import pytest

from tokenbench.profiles import get_profile
from tokenbench.sim.collect import CollectConfig, CollectionConfigError, collect
from tokenbench.sim.dataset import config_hash, read_manifest
from tokenbench.sim.instructions import NAVIGATOR_VERSION
from tokenbench.train.collect import ensure_data, recipe_collections
from tokenbench.train.hashes import data_key, encoder_hash
from tokenbench.train.recipe import Recipe, apply_overrides


def recipe(**data) -> Recipe:
    return apply_overrides(Recipe(), {"data": {"tracks": ["tiny"], "episodes": 1, **data}}, "test")


def test_variants_are_collected_beside_the_track_and_filled_later(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    data = tmp_path / "data"
    assert [c[0].name for c in recipe_collections(data, recipe(variants=1))] == ["tiny", "variants-tiny"]
    dirs = ensure_data(data, recipe(), progress=False)  # no variants: the track only
    assert dirs == [data / "tiny"]
    kept = (data / "tiny" / read_manifest(data / "tiny").episodes[0]["file"]).stat().st_mtime_ns
    # the recipe gained variants: the stage-0 layout is completed, the track's episodes are untouched
    dirs = ensure_data(data, recipe(variants=1), progress=False)
    assert dirs == [data / "tiny", data / "variants-tiny"]
    assert [e["route"] for e in read_manifest(data / "variants-tiny").episodes] == ["t01~straight"]
    assert (data / "tiny" / read_manifest(data / "tiny").episodes[0]["file"]).stat().st_mtime_ns == kept
    assert read_manifest(data / "variants-tiny").config["routes"] == "variants"
    # a recipe without variants does not read the variants lying in the same folder
    assert ensure_data(data, recipe(), progress=False) == [data / "tiny"]


def test_a_users_own_collection_is_used_as_it_is(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    own = tmp_path / "mine"
    collect(own, CollectConfig(track="tiny"), 1, progress=False)
    assert ensure_data(own, recipe(variants=1), progress=False) == [own]
    assert not (own / "variants-tiny").exists()


def test_variants_enter_the_data_hash_only_when_there_are_any():
    base = Recipe()
    assert "variants" not in data_key(base)  # the checkpoints trained before variants keep their hashes
    expected = {k: v for k, v in dataclasses.asdict(base.data).items() if k != "variants"}
    assert data_key(base) == expected | {"navigator": NAVIGATOR_VERSION}
    with_variants = dataclasses.replace(base, data=dataclasses.replace(base.data, variants=16))
    profile = get_profile("default")
    assert encoder_hash(profile, with_variants) != encoder_hash(profile, base)


def test_a_stage0_collection_from_another_navigator_is_refused(tmp_path, monkeypatch):
    """Episodes whose instructions an older navigator chose are not mixed into training, even finished."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    data = tmp_path / "data"
    ensure_data(data, recipe(), progress=False)
    manifest_file = data / "tiny" / "manifest.json"
    manifest = json.loads(manifest_file.read_text())
    manifest["config"]["navigator"] = NAVIGATOR_VERSION - 1
    manifest["config_hash"] = config_hash(manifest["config"])
    manifest_file.write_text(json.dumps(manifest))
    with pytest.raises(CollectionConfigError, match="navigator"):
        ensure_data(data, recipe(), progress=False)


def test_the_navigator_version_enters_the_collection_and_the_data_hash():
    assert CollectConfig(track="tiny").to_dict()["navigator"] == NAVIGATOR_VERSION
    assert data_key(Recipe())["navigator"] == NAVIGATOR_VERSION
