"""scripts/fit_encoder.py: stage 1 alone under a changed length or seed, into its own checkpoint."""

import json

import pytest
import torch

from tokenbench.profiles import get_profile
from tokenbench.train.checkpoints import read_meta
from tokenbench.train.hashes import encoder_hash
from tokenbench.train.recipe import Recipe
from tokenbench.train.synthetic import write_synthetic_episodes


@pytest.fixture(scope="module")
def fit(load_script):
    return load_script("fit_encoder")


def test_the_recipe_changes_only_the_steps_and_the_seed(fit):
    base = Recipe.for_profile(get_profile("smoke"))
    changed = fit.encoder_recipe("smoke", 7, 3)
    assert changed.encoder.steps == 7 and changed.seed == 3
    assert changed.encoder.batch == base.encoder.batch and changed.adapt == base.adapt
    assert fit.encoder_recipe("smoke", None, None) == base
    with pytest.raises(SystemExit, match="--steps must be >= 1"):
        fit.encoder_recipe("smoke", 0, None)


def test_a_fit_writes_its_checkpoint_and_report_and_never_overwrites(fit, tmp_path):
    data = write_synthetic_episodes(tmp_path / "train", episodes=4, steps=16)
    out = tmp_path / "enc" / "s3.safetensors"
    report = fit.fit_encoder(data, out, "smoke", steps=3, seed=1, progress=False)
    recipe = fit.encoder_recipe("smoke", 3, 1)
    meta = read_meta(out)
    assert meta["stage"] == "encoder" and meta["profile"] == "smoke"
    assert meta["config_hash"] == report["config_hash"] == encoder_hash(get_profile("smoke"), recipe)
    assert meta["config_hash"] != encoder_hash(get_profile("smoke"), Recipe.for_profile(get_profile("smoke")))
    written = json.loads(out.with_suffix(".json").read_text())
    assert written["fit"]["steps"] == 3 and written["seed"] == 1
    channels = written["heldout"]["bev_bce_per_channel"]
    assert list(channels) == ["drivable", "markings", "vehicles"]  # sorted by the report writer
    # the overall BCE is the mean of the channels' (each channel has the same number of cells)
    assert written["heldout"]["bev_bce"] == pytest.approx(sum(channels.values()) / 3, rel=1e-5)
    with pytest.raises(SystemExit, match="never overwritten"):
        fit.fit_encoder(data, out, "smoke", steps=3, seed=1, progress=False)
    with pytest.raises(SystemExit, match=".safetensors"):
        fit.fit_encoder(data, tmp_path / "enc.pt", "smoke", steps=3, progress=False)


def test_the_seed_draws_the_initial_weights_too(fit, tmp_path):
    data = write_synthetic_episodes(tmp_path / "train", episodes=4, steps=16)
    from safetensors.torch import load_file

    a, b, c = (tmp_path / f"{n}.safetensors" for n in "abc")
    fit.fit_encoder(data, a, "smoke", steps=1, seed=0, progress=False)
    fit.fit_encoder(data, b, "smoke", steps=1, seed=0, progress=False)
    fit.fit_encoder(data, c, "smoke", steps=1, seed=1, progress=False)
    ta, tb, tc = (load_file(str(p)) for p in (a, b, c))
    assert all(torch.equal(ta[k], tb[k]) for k in ta)  # deterministic
    assert any(not torch.equal(ta[k], tc[k]) for k in ta)
