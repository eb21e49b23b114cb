"""Training stages end to end on tiny synthetic episodes (smoke profile): files, resumption, refusals."""

import dataclasses
import json
import pickle

import pytest
import torch
from safetensors.torch import load_file

from tokenbench.cli import main as cli_main
from tokenbench.model import build_mllm
from tokenbench.profiles import get_profile
from tokenbench.train import CheckpointError, ensure_trained
from tokenbench.train.checkpoints import (
    adapt_path,
    all_token_path,
    encoder_path,
    report_path,
    save_checkpoint,
)
from tokenbench.train.loading import load_mllm
from tokenbench.train.loop import fit
from tokenbench.train.recipe import OptimRecipe, Recipe
from tokenbench.train.synthetic import write_synthetic_episodes

P = get_profile("smoke")
REDUCERS = ["all", "random", "storm"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("smoke")
    data = write_synthetic_episodes(root / "data", episodes=4, steps=24)
    weights = ensure_trained(P, REDUCERS, "finetune", data_dir=data, weights_dir=root / "w", progress=False)
    return data, weights


def test_every_stage_writes_a_checkpoint_and_an_open_loop_report(trained):
    _, w = trained
    assert encoder_path(w).is_file()
    for ckpt in (
        all_token_path(w, "proxy"),
        adapt_path(w, "proxy", "random", P.budget),
        adapt_path(w, "proxy", "storm", P.budget),
    ):
        assert ckpt.is_file()
        report = json.loads(report_path(ckpt).read_text())
        assert set(report["open_loop"]) >= {"l1", "ade", "fde", "samples"}
        assert report["open_loop"]["samples"] > 0 and report["fit"]["steps"] > 0
    heldout = json.loads(report_path(encoder_path(w)).read_text())["heldout"]
    assert heldout["frames"] > 0


def test_finished_stages_are_skipped_and_never_rewritten(trained):
    data, w = trained
    files = sorted(w.rglob("*.safetensors"))
    before = {f: f.stat().st_mtime_ns for f in files}
    assert ensure_trained(P, REDUCERS, "finetune", data_dir=data, weights_dir=w, progress=False) == w
    assert {f: f.stat().st_mtime_ns for f in files} == before
    with pytest.raises(CheckpointError, match="never overwritten"):
        save_checkpoint(files[0], {"x": torch.zeros(1)}, {"config_hash": "x"})


def test_loaded_model_has_the_trained_weights(trained):
    _, w = trained
    model = load_mllm(P, "storm", weights=w)
    stored = load_file(str(adapt_path(w, "proxy", "storm", P.budget)))
    torch.testing.assert_close(model.head.net[0].weight, stored["head.net.0.weight"])
    torch.testing.assert_close(model.reducer.input_norm.weight, stored["reducer.input_norm.weight"])
    base = load_file(str(all_token_path(w, "proxy")))
    name = next(k for k in base if k.startswith("llm."))
    torch.testing.assert_close(model.llm.state_dict()[name[4:]], base[name])


def test_checkpoint_from_another_config_is_refused(trained):
    data, w = trained
    changed = dataclasses.replace(P, train={**P.train, "adapt": {**P.train["adapt"], "steps": 5}})
    with pytest.raises(CheckpointError, match="config hash"):
        load_mllm(changed, "storm", weights=w)
    with pytest.raises(CheckpointError, match="config hash"):
        ensure_trained(changed, ["storm"], "finetune", data_dir=data, weights_dir=w, progress=False)
    # the encoder and all-token checkpoints do not depend on the adaptation recipe: still loadable
    assert load_mllm(changed, "all", weights=w).reducer.id == "all"


def test_loading_never_unpickles(trained, monkeypatch):
    _, w = trained

    def refuse(*args, **kwargs):
        raise AssertionError("a pickle load was attempted")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    for reducer in REDUCERS:
        load_mllm(P, reducer, weights=w)
    assert all(f.suffix in (".safetensors", ".json") for f in w.rglob("*") if f.is_file())


def test_plug_protocol_takes_training_free_reducers_only(trained):
    data, w = trained
    with pytest.raises(ValueError, match="learned"):
        ensure_trained(P, ["storm"], "plug", data_dir=data, weights_dir=w, progress=False)
    plugged = load_mllm(P, "tome", weights=w, protocol="plug")
    base = load_mllm(P, "all", weights=w)
    torch.testing.assert_close(plugged.head.net[0].weight, base.head.net[0].weight)
    with pytest.raises(CheckpointError, match="learned"):
        load_mllm(P, "storm", weights=w, protocol="plug")
    with pytest.raises(CheckpointError, match="tokenbench train"):
        load_mllm(P, "tome", weights=w)  # no adapted ToMe in this directory


def test_cli_train_and_bad_input(trained, capsys):
    data, w = trained
    assert (
        cli_main(
            [
                "train",
                "--profile",
                "smoke",
                "--reducers",
                "random,storm",
                "--data",
                str(data),
                "--out",
                str(w),
                "--no-progress",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "storm" in out and "ade" in out and str(w) in out
    with pytest.raises(SystemExit) as exc:
        cli_main(["train", "--profile", "smoke", "--reducers", "nope", "--out", str(w)])
    assert exc.value.code == 2
    assert "unknown reducer" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # the same check as `tokenbench run`'s (run.validate)
        cli_main(["train", "--profile", "smoke", "--protocol", "plug", "--reducers", "tome,storm",
                  "--out", str(w)])
    assert exc.value.code == 2
    assert "training-free reducers only; storm are learned" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["train", "--profile", "huge"])


def test_fit_reduces_a_simple_loss():
    torch.manual_seed(0)
    x = torch.randn(64, 3)
    y = x @ torch.tensor([1.0, -2.0, 0.5])
    w = torch.nn.Parameter(torch.zeros(3))
    report = fit(
        [w],
        lambda idx, step: (x[idx] @ w - y[idx]).abs().mean(),
        64,
        OptimRecipe(steps=150, batch=16, lr=0.05, warmup=5),
        seed=0,
        desc="t",
        progress=False,
    )
    assert report.loss_last < 0.25 * report.loss_first


def test_recipe_overrides_are_checked():
    with pytest.raises(ValueError, match="unknown recipe field"):
        Recipe.for_profile(dataclasses.replace(P, train={"adapt": {"stepz": 1}}))
    assert Recipe.for_profile(P).adapt.steps == P.train["adapt"]["steps"]


def test_hf_checkpoint_is_frozen_from_the_start(trained, tmp_path, tiny_hf_llm):
    data, _ = trained
    tiny_hf_llm(tmp_path / "llama", "llama", layers=1)
    before = load_file(str(tmp_path / "llama" / "model.safetensors"))
    w = ensure_trained(
        P,
        ["all", "random"],
        "finetune",
        data_dir=data,
        weights_dir=tmp_path / "w",
        progress=False,
        llm=tmp_path / "llama",
    )
    model = load_mllm(P, "random", weights=w, llm_path=tmp_path / "llama")
    stored = load_file(str(all_token_path(w, model.llm_tag)))
    assert not any(k.startswith("llm.") for k in stored)  # only projector + head were trained
    for name, value in model.llm.state_dict().items():
        if name in before:
            torch.testing.assert_close(value, before[name])


def test_large_proxy_llm_trains_beside_the_base_one(trained, tmp_path):
    """`--llm-size large`: the profile's larger proxy LLM, its checkpoints under proxy-large/, never mixed
    with the base LLM's."""
    data, _ = trained
    w = ensure_trained(
        P, ["all", "random"], "finetune", data_dir=data, weights_dir=tmp_path / "w", progress=False,
        llm_size="large",
    )
    model = load_mllm(P, "random", weights=w, llm_size="large")
    assert model.llm_tag == "proxy-large"
    assert all_token_path(w, "proxy-large").is_file()
    assert adapt_path(w, "proxy-large", "random", P.budget).is_file()
    assert not all_token_path(w, "proxy").exists()
    cfg = model.llm.config
    assert (cfg.hidden_size, cfg.num_hidden_layers) == (P.llm_large.hidden, P.llm_large.layers)
    assert (P.llm_large.hidden, P.llm_large.layers) != (P.llm.hidden, P.llm.layers)
    stored = load_file(str(all_token_path(w, "proxy-large")))
    for name, value in model.llm.state_dict().items():  # the trained LLM is the one loaded
        torch.testing.assert_close(value, stored[f"llm.{name}"].to(value.dtype))
    with torch.no_grad():
        wp = model.stream_step(**model.example_inputs(), generator=torch.Generator().manual_seed(0))
    assert tuple(wp.shape) == (1, 10, 2)
    with pytest.raises(CheckpointError):
        load_mllm(P, "random", weights=w)  # the base LLM's checkpoints are not there


def test_shipped_float16_copies_load_with_the_same_hash(trained, tmp_path):
    from tokenbench.train.ship import ship

    _, w = trained
    dest = ship(w, "smoke", dest=tmp_path / "shipped")
    assert json.loads((dest / "config.json").read_text())["profile_config_hash"] == P.config_hash()
    shipped = load_mllm(P, "storm", weights=dest)
    original = load_mllm(P, "storm", weights=w)
    torch.testing.assert_close(shipped.head.net[0].weight, original.head.net[0].weight, rtol=1e-3, atol=1e-3)
    assert (
        load_file(str(adapt_path(dest, "proxy", "storm", P.budget)))["head.net.0.weight"].dtype
        == torch.float16
    )


@pytest.fixture
def packaged_smoke(trained, tmp_path, monkeypatch):
    """The smoke weights shipped into a temporary package folder, with an empty TOKENBENCH_HOME:
    (data, packaged weights root)."""
    from tokenbench.train import weights_dirs
    from tokenbench.train.ship import ship

    data, w = trained
    packaged = tmp_path / "assets" / "weights"
    ship(w, "smoke", dest=packaged / "smoke")
    monkeypatch.setattr(weights_dirs, "PACKAGED_WEIGHTS", packaged)
    monkeypatch.setenv("TOKENBENCH_HOME", str(tmp_path / "home"))
    return data, packaged


def test_what_the_shipped_weights_lack_is_trained_outside_the_package(packaged_smoke, tmp_path):
    from tokenbench.train import is_packaged

    data, packaged = packaged_smoke
    shipped = {f: f.stat().st_mtime_ns for f in packaged.rglob("*") if f.is_file()}

    # what the package has: used in place
    assert ensure_trained(P, ["random"], "finetune", data_dir=data, progress=False) == packaged / "smoke"
    # another budget: trained in the user's folder, beside a copy of the shipped checkpoints
    root = ensure_trained(P, ["random"], "finetune", data_dir=data, progress=False, budget=10)
    assert root == tmp_path / "home" / "smoke" and not is_packaged(root) and is_packaged(packaged / "smoke")
    assert adapt_path(root, "proxy", "random", 10).is_file() and encoder_path(root).is_file()
    assert {f: f.stat().st_mtime_ns for f in packaged.rglob("*") if f.is_file()} == shipped
    assert not adapt_path(packaged / "smoke", "proxy", "random", 10).exists()
    # asked again, nothing is retrained and the same folder answers
    before = {f: f.stat().st_mtime_ns for f in root.rglob("*.safetensors")}
    assert ensure_trained(P, ["random"], "finetune", data_dir=data, progress=False, budget=10) == root
    assert {f: f.stat().st_mtime_ns for f in root.rglob("*.safetensors")} == before
    load_mllm(P, "random", 10, weights=root)  # loads: the copy and the new checkpoint agree


def test_dagger_round_trains_on_from_behaviour_cloning(trained):
    from tokenbench.sim.dataset import read_manifest
    from tokenbench.train.checkpoints import behaviour_cloning_path, read_meta
    from tokenbench.train.trainer import Trainer

    data, w = trained
    bc, final = behaviour_cloning_path(w, "proxy"), all_token_path(w, "proxy")
    assert read_meta(bc)["stage"] == "behaviour-cloning" and read_meta(final)["stage"] == "all-token"
    bc_w, final_w = load_file(str(bc)), load_file(str(final))
    assert bc_w.keys() == final_w.keys()
    assert any(not torch.equal(bc_w[k], final_w[k]) for k in bc_w)  # training went on
    report = json.loads(report_path(final).read_text())
    assert report["fit"]["steps"] == P.train["dagger"]["optim"]["steps"]
    assert "tiny" in report["dagger_learner_ds"]

    trainer = Trainer(P, w, data, None, "base", progress=False)
    (collection,) = trainer.dagger_data()  # finished: nothing is collected again
    manifest = read_manifest(collection)
    assert len(manifest.episodes) == P.train["dagger"]["episodes"]
    assert manifest.config["agent"] == trainer.dagger_dir().name and collection.parent.parent == data
    # stage 3 trains on expert + DAgger samples; stage 0's episode list never includes the DAgger data
    n_expert = len(trainer.store("train"))
    frames = trainer.samples("train+dagger").frame_index
    assert (frames >= n_expert).any() and (frames < n_expert).any()
    assert len(trainer.bank("train+dagger")) == n_expert + len(trainer.store("dagger1"))
    from tokenbench.train.collect import episode_dirs

    assert episode_dirs(data) == [data]


def test_missing_dagger_data_is_recollected_by_the_cloned_model(trained, tmp_path):
    import shutil

    from tokenbench.sim.dataset import read_manifest
    from tokenbench.train.trainer import Trainer

    data, w = trained
    copy = tmp_path / "data"
    shutil.copytree(data, copy)
    trainer = Trainer(P, w, copy, None, "base", progress=False)
    (original,) = [p for p in trainer.dagger_dir().iterdir()]
    before = read_manifest(original).episodes
    shutil.rmtree(trainer.dagger_dir())
    trainer.encoder(), trainer.all_token()  # the final all-token model, as stage 3 of a new budget has it
    final_head = trainer.base.head.net[0].weight.clone()
    (collection,) = trainer.dagger_data()
    after = read_manifest(collection).episodes
    # the behaviour-cloned model drove again (same episodes), and the base still holds the final model
    assert [(e["id"], e["steps"], e["ds"]) for e in after] == [(e["id"], e["steps"], e["ds"]) for e in before]
    torch.testing.assert_close(trainer.base.head.net[0].weight, final_head)


def test_restarted_dagger_round_begins_at_the_initial_weights(trained):
    from tokenbench.train.trainer import Trainer

    data, w = trained
    trainer = Trainer(P, w, data, None, "base", progress=False)
    trainer.encoder(), trainer.behaviour_cloning()
    fresh = build_mllm(P, "all", seed=trainer.recipe.seed)
    assert not torch.equal(trainer.base.head.net[0].weight, fresh.head.net[0].weight)
    trainer.reinitialise_base()
    for part in ("llm", "projector", "head"):
        for (name, value), ref in zip(
            getattr(trainer.base, part).state_dict().items(), getattr(fresh, part).state_dict().values()
        ):
            torch.testing.assert_close(value, ref, msg=f"{part}.{name}")
    assert not torch.equal(trainer.base.encoder.state_dict()[next(iter(fresh.encoder.state_dict()))],
                           next(iter(fresh.encoder.state_dict().values())))  # the trained encoder stays


def test_no_dagger_round_means_behaviour_cloning_is_stage_2(tmp_path):
    from tokenbench.train.hashes import all_token_hash, behaviour_cloning_hash
    from tokenbench.train.trainer import Trainer

    bc_only = dataclasses.replace(P, train={**P.train, "dagger": {"episodes": 0}})
    trainer = Trainer(bc_only, tmp_path / "w", tmp_path / "data", None, "base", progress=False)
    assert trainer.behaviour_cloning_ckpt() == trainer.all_token_ckpt()
    assert trainer.adapt_split == "train"
    recipe = Recipe.for_profile(bc_only)
    assert all_token_hash(trainer.base, recipe) == behaviour_cloning_hash(trainer.base, recipe)
    with_dagger = Recipe.for_profile(P)
    assert all_token_hash(trainer.base, with_dagger) != behaviour_cloning_hash(trainer.base, with_dagger)


def test_sample_and_feature_concatenation_shift_the_second_part():
    from tokenbench.train.data import FeatureBank, SampleSet

    def samples(first_frame: int, n: int, text: int = 4) -> SampleSet:
        idx = torch.arange(first_frame, first_frame + n).unsqueeze(1).repeat(1, 2)
        return SampleSet(idx, torch.zeros(n, 10, 2), torch.zeros(n, text, dtype=torch.long),
                         torch.ones(n, text, dtype=torch.bool), ["x"] * n)

    def bank(frames: int, value: float) -> FeatureBank:
        zeros = torch.zeros(frames, 3)
        return FeatureBank(torch.full((frames, 3, 2), value), zeros, zeros.unsqueeze(-1))

    joined = SampleSet.concat(samples(0, 5), samples(0, 2), second_offset=5)
    assert joined.frame_index[:, 0].tolist() == [0, 1, 2, 3, 4, 5, 6]
    feats = FeatureBank.concat(bank(5, 0.0), bank(2, 1.0))
    assert len(feats) == 7 and feats.window(joined.frame_index[-1:]).tokens.eq(1.0).all()
    three = FeatureBank.concat(bank(5, 0.0), bank(2, 1.0), bank(1, 2.0))  # = concat(concat(a, b), c)
    assert torch.equal(three.tokens, FeatureBank.concat(feats, bank(1, 2.0)).tokens)
    with pytest.raises(ValueError, match="at least one"):
        FeatureBank.concat()
    with pytest.raises(ValueError, match="text lengths"):
        SampleSet.concat(samples(0, 2), samples(0, 2, text=5), 2)


def test_frame_store_holds_the_frames_once(tmp_path):
    """The episodes' arrays become views of the store's joined tensors (same values, no second copy)."""
    import numpy as np

    from tokenbench.sim.dataset import load_episodes
    from tokenbench.train.data import FrameStore

    data = write_synthetic_episodes(tmp_path / "data", episodes=3, steps=5)
    before = [{k: v.copy() for k, v in ep.arrays.items()} for ep in load_episodes(data)]
    episodes = load_episodes(data)
    store = FrameStore.from_episodes(episodes)
    for ep, start, old in zip(episodes, store.offsets, before, strict=True):
        for name in ("rgb", "bev", "speed", "waypoints"):
            assert np.array_equal(ep.arrays[name], old[name])
            assert np.shares_memory(ep.arrays[name], getattr(store, name).numpy())
            assert np.array_equal(getattr(store, name)[start : start + ep.steps].numpy(), old[name])


def test_stage3_parent_drops_its_data_before_starting_workers(trained, tmp_path, monkeypatch):
    """With --workers N the parent only waits: it frees its frames and features first (a parent holding
    every frame of two DAgger rounds beside two workers was killed for memory)."""
    import shutil

    from tokenbench.train import pipeline

    _, w = trained
    fresh = tmp_path / "w"
    shutil.copytree(w, fresh)
    shutil.rmtree(fresh / "proxy" / "adapt")
    seen, created = {}, []
    real_init = pipeline.Trainer.__init__

    def spy_init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        created.append(self)

    def fake_run_workers(prof, todo, *args):
        seen["todo"] = todo
        seen["cached"] = [t for t in created if t._banks or t._samples or t._stores]

    monkeypatch.setattr(pipeline.Trainer, "__init__", spy_init)
    monkeypatch.setattr(pipeline, "run_workers", fake_run_workers)
    data = trained[0]
    ensure_trained(P, ["random", "storm"], "finetune", data_dir=data, weights_dir=fresh, progress=False,
                   workers=2)
    assert seen["todo"] == ["random", "storm"]
    assert created and seen["cached"] == []


def test_stage3_in_this_process_fits_at_the_workers_one_thread(trained, tmp_path, monkeypatch):
    """--workers 1 and --workers N give the same stage-3 weights: every fit runs at one torch thread
    (at 2 threads SToRM's hard argmax turned last-bit differences into other weights)."""
    import shutil

    import torch

    from tokenbench.train import pipeline

    data, w = trained
    fresh = tmp_path / "w"
    shutil.copytree(w, fresh)
    shutil.rmtree(fresh / "proxy" / "adapt")
    seen = []
    monkeypatch.setattr(pipeline.Trainer, "adapt", lambda self, rid, budget: seen.append(
        (rid, torch.get_num_threads())))
    ensure_trained(P, ["random", "storm"], "finetune", data_dir=data, weights_dir=fresh, progress=False,
                   workers=1, threads=2)
    assert seen == [("random", pipeline.STAGE3_THREADS), ("storm", pipeline.STAGE3_THREADS)]
    assert pipeline.STAGE3_THREADS == 1


def test_every_stage3_fit_pins_one_thread_and_restores_the_callers(trained, monkeypatch):
    """adapt_reducer itself fits at STAGE3_THREADS, so pilot scripts calling it directly fit as the
    pipeline does."""
    import torch

    from tokenbench.train import adapt
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer, with_reducer

    data, w = trained
    trainer = Trainer(P, w, data, None, "base", progress=False)
    trainer.encoder(), trainer.all_token()  # finished: loaded, not trained
    model = with_reducer(trainer.base, "random", P.budget, trainer.recipe.seed)
    seen = []
    monkeypatch.setattr(adapt, "fit", lambda *a, **k: seen.append(torch.get_num_threads()))
    with torch_threads(2):
        adapt.adapt_reducer(model, trainer.bank(trainer.adapt_split), trainer.adapt_samples(), trainer.recipe)
        assert torch.get_num_threads() == 2
    assert seen == [adapt.STAGE3_THREADS] == [1]


def test_dagger_collection_in_worker_processes_equals_one_process(trained, tmp_path):
    """Episodes are spread over worker processes one per task; the manifest comes out in plan order
    with the same episodes as a one-process collection."""
    import shutil

    from tokenbench.sim.dataset import read_manifest
    from tokenbench.train.trainer import Trainer

    data, w = trained
    three = dataclasses.replace(P, train={**P.train, "dagger": {**P.train["dagger"], "episodes": 3}})
    manifests = []
    for workers in (1, 2):
        copy = tmp_path / f"data-{workers}"
        shutil.copytree(data, copy, ignore=shutil.ignore_patterns("dagger-*"))
        trainer = Trainer(three, w, copy, None, "base", progress=False, workers=workers)
        trainer.encoder(), trainer.behaviour_cloning()
        (collection,) = trainer.dagger_data()
        manifests.append(read_manifest(collection).episodes)
    one, two = manifests
    assert len(one) == 3
    def key(entries):
        return [(e["id"], e["steps"], e["sha256"]) for e in entries]

    assert key(one) == key(two)


def test_dagger_round_draws_kind_balanced_batches(trained, tmp_path, monkeypatch):
    import shutil

    import tokenbench.train.all_token as all_token_module
    from tokenbench.train.trainer import Trainer

    data, w = trained
    root = tmp_path / "w"
    shutil.copytree(w, root, ignore=shutil.ignore_patterns("all-token.*", "adapt"))
    seen = []
    real_fit = all_token_module.fit

    def spy(*args, weights=None, **kwargs):
        seen.append(weights)
        return real_fit(*args, weights=weights, **kwargs)

    monkeypatch.setattr(all_token_module, "fit", spy)
    trainer = Trainer(P, root, data, None, "base", progress=False)
    trainer.encoder(), trainer.all_token()  # behaviour cloning is finished: only the DAgger round trains
    (weights,) = seen
    samples = trainer.samples("train+dagger")
    assert trainer.recipe.balance == "kind" and weights is not None and weights.shape == (len(samples),)
    per_kind = {}
    for k, wk in zip(samples.kinds, weights.tolist()):
        per_kind[k] = per_kind.get(k, 0.0) + wk
    assert all(v == pytest.approx(1 / len(per_kind)) for v in per_kind.values())


def test_batch_balancing_enters_the_hashes_unless_uniform():
    from tokenbench.train.hashes import adapt_hash, all_token_hash

    model = build_mllm(P, "storm", seed=0)
    kind = Recipe.for_profile(P)
    none = dataclasses.replace(kind, balance="none")
    assert all_token_hash(model, kind) != all_token_hash(model, none)
    assert adapt_hash(model, kind) != adapt_hash(model, none)


def test_a_reducers_training_key_enters_the_adapt_hash_and_an_empty_one_does_not():
    from tokenbench.train.hashes import adapt_hash

    recipe = Recipe.for_profile(P)
    storm = build_mllm(P, "storm", seed=0)
    default_hash = adapt_hash(storm, recipe)
    storm.reducer.score_scale = 1.0  # eq. 8 literally: no key, the hash of checkpoints from before it
    assert storm.reducer.training_key() == {}
    assert adapt_hash(storm, recipe) != default_hash
    storm.reducer.score_scale = 0.5
    assert len({adapt_hash(storm, recipe), default_hash}) == 2
    rand = build_mllm(P, "random", seed=0)
    assert rand.reducer.training_key() == {}


def test_stale_copies_of_shipped_weights_are_replaced_and_trained_ones_kept(packaged_smoke):
    import shutil

    from tokenbench.train import weights_dirs

    data, packaged = packaged_smoke
    root = ensure_trained(P, ["random"], "finetune", data_dir=data, progress=False, budget=10)
    trained_here = adapt_path(root, "proxy", "random", 10)
    mtime = trained_here.stat().st_mtime_ns
    # an older package's copy: another shipped checkpoint's bytes where the encoder's copy is
    stale = encoder_path(root)
    shutil.copyfile(all_token_path(packaged / "smoke", "proxy"), stale)
    assert weights_dirs.user_weights_dir(P, packaged / "smoke") == root
    assert stale.read_bytes() == encoder_path(packaged / "smoke").read_bytes()
    assert trained_here.stat().st_mtime_ns == mtime  # trained here (no stored_dtype): never touched
    load_mllm(P, "random", 10, weights=root)


def test_maneuver_variants_pilot_script_runs_on_the_smoke_model(trained, load_script, tmp_path, monkeypatch):
    """scripts/pilot_maneuver_variants.py end to end on the smoke weights: one variant episode, one route."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    data, weights = trained
    module = load_script("pilot_maneuver_variants")
    before = {p.name: p.stat().st_mtime_ns for p in weights.rglob("*.safetensors")}
    out = tmp_path / "pilot"
    argv = ["--profile", "smoke", "--weights", str(weights), "--data", str(data), "--variants", "2",
            "--routes", "t01", "--workers", "1", "--out", str(out)]
    assert module.main(argv) == 0
    report = json.loads((out / "pilot.json").read_text())
    assert report["variant_episodes"] == {"train": 1, "heldout": 1}
    for side in ("with_variants", "without_variants"):
        assert set(report[side]["closed_loop"]) == {"0"}
        assert set(report[side]["closed_loop"]["0"]["per_route"]) == {"t01"}
        assert "probe_heldout_variants" in report[side]
    fitted = out / "all-token-variants.safetensors"
    stat = fitted.stat()
    # a rerun with more runs keeps the fit and run 0, and adds run 1
    assert module.main([*argv, "--runs", "2"]) == 0
    again = json.loads((out / "pilot.json").read_text())
    for side in ("with_variants", "without_variants"):
        assert again[side]["closed_loop"]["0"] == report[side]["closed_loop"]["0"]
        assert set(again[side]["closed_loop"]) == {"0", "1"} and again[side]["closed_loop_ds"]["runs"] == 2
    assert fitted.stat().st_mtime_ns == stat.st_mtime_ns and fitted.stat().st_ino == stat.st_ino
    # the pipeline's own checkpoints are never written by the pilot
    assert {p.name: p.stat().st_mtime_ns for p in weights.rglob("*.safetensors")} == before


@pytest.mark.parametrize("name", ["pilot_dagger_round2", "pilot_maneuver_variants"])
def test_pilots_refuse_a_profile_with_several_dagger_rounds(name, tmp_path, monkeypatch):
    """Both pilots measure against a one-round model: with the default profile's two rounds they exit with
    a message naming the commit to reproduce them at, before touching anything."""
    import importlib
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    module = importlib.import_module(name)
    out = tmp_path / "pilot"
    with pytest.raises(SystemExit, match="a7d7ce4"):
        module.main(["--profile", "default", "--weights", str(tmp_path / "w"), "--out", str(out)])
    assert not (out / "pilot.json").exists()


def test_dagger_round2_pilot_script_runs_on_the_smoke_model(trained, tmp_path, monkeypatch):
    """scripts/pilot_dagger_round2.py end to end on the smoke weights: one round-2 episode, one route."""
    import importlib.util
    from pathlib import Path

    from tokenbench.train.threads import torch_threads

    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    data, weights = trained
    # imported by name (not from its file): its learner factory is pickled for the collection workers
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    module = importlib.import_module("pilot_dagger_round2")
    before = {p.name: p.stat().st_mtime_ns for p in weights.rglob("*.safetensors")}
    out = tmp_path / "pilot"
    argv = ["--profile", "smoke", "--weights", str(weights), "--data", str(data), "--episodes", "1",
            "--tracks", "tiny", "--runs", "1", "--routes", "t01", "--workers", "1", "--out", str(out)]
    with torch_threads(torch.get_num_threads()):  # the pilot sets its own thread count
        assert module.main(argv) == 0
    report = json.loads((out / "pilot.json").read_text())
    assert report["samples"]["round2"] > 0
    for side in ("round1", "round2"):
        assert set(report[side]["closed_loop"]["tiny"]["0"]) == {"t01"}
        assert report[side]["closed_loop_summary"]["tiny"]["runs"]["0"]["ends"]
        assert report[side]["open_loop"]["l1"] >= 0
    # the round-2 fit moved the weights away from round 1's
    assert report["round2"]["open_loop"] != report["round1"]["open_loop"]
    fitted = out / "all-token-round2.safetensors"
    stat = fitted.stat()
    # a rerun with a second run keeps the fit and run 0, and adds run 1
    argv[argv.index("--runs") + 1] = "2"
    with torch_threads(torch.get_num_threads()):
        assert module.main(argv) == 0
    again = json.loads((out / "pilot.json").read_text())
    for side in ("round1", "round2"):
        assert again[side]["closed_loop"]["tiny"]["0"] == report[side]["closed_loop"]["tiny"]["0"]
        assert set(again[side]["closed_loop"]["tiny"]) == {"0", "1"}
    assert fitted.stat().st_mtime_ns == stat.st_mtime_ns and fitted.stat().st_ino == stat.st_ino
    assert {p.name: p.stat().st_mtime_ns for p in weights.rglob("*.safetensors")} == before


def test_dagger_rounds_must_be_positive():
    from tokenbench.train.recipe import DaggerRecipe

    with pytest.raises(ValueError, match="rounds must be >= 1"):
        DaggerRecipe(rounds=0)


def test_shipped_default_checkpoints_keep_their_config_hashes(tmp_path):
    """Every shipped checkpoint's stored hash is the one the current code computes (the encoder, behaviour
    cloning, every DAgger round's model, every adapter): a recipe field added with a neutral default
    (variants = 0) must not move any of them."""
    from tokenbench.train.checkpoints import read_meta
    from tokenbench.train.trainer import Trainer, with_reducer
    from tokenbench.train.weights_dirs import PACKAGED_WEIGHTS

    root = PACKAGED_WEIGHTS / "default"
    if not encoder_path(root).exists():
        pytest.skip(f"no shipped default weights in {root}")
    trainer = Trainer(get_profile("default"), root, tmp_path, None, "base", progress=False)
    rounds = [trainer.round_ckpt(r) for r in range(trainer.recipe.dagger.rounds + 1)]  # BC .. all-token
    for path, chash in (trainer.encoder_ckpt(), *rounds):
        assert read_meta(path)["config_hash"] == chash, path
    shipped = sorted(all_token_path(root, "proxy").parent.glob("adapt/*.safetensors"))
    assert shipped
    for ckpt in shipped:
        reducer, budget = ckpt.stem.split("@")
        model = with_reducer(trainer.base, reducer, int(budget), trainer.recipe.seed)
        assert read_meta(ckpt)["config_hash"] == trainer.adapt_ckpt(model)[1], ckpt


def test_two_dagger_rounds_chain_their_learners(trained, tmp_path):
    """rounds = 2: round 1 is the one-round recipe's all-token model (same hash, same data), round 2's
    learner is round 1's model, its episodes continue the seed offsets, and it trains on expert + both."""
    import shutil

    from tokenbench.sim.dataset import read_manifest
    from tokenbench.train.checkpoints import dagger_round_path, read_meta
    from tokenbench.train.dagger_workers import build_learner
    from tokenbench.train.trainer import Trainer

    data, w = trained
    two = dataclasses.replace(P, train={**P.train, "dagger": {**P.train["dagger"], "rounds": 2}})
    root, copy = tmp_path / "w", tmp_path / "data"
    shutil.copytree(w, root)
    shutil.copytree(data, copy)
    one = Trainer(P, root, copy, None, "base", progress=False)
    trainer = Trainer(two, root, copy, None, "base", progress=False)
    assert trainer.round_ckpt(1)[1] == one.all_token_ckpt()[1] != trainer.all_token_ckpt()[1]
    assert trainer.dagger_dir(1) == one.dagger_dir() != trainer.dagger_dir(2)
    # the one-round model serves as round 1: it only has to be where a two-round recipe keeps round 1
    final = all_token_path(root, "proxy")
    for suffix in (".safetensors", ".json"):
        shutil.move(final.with_suffix(suffix), dagger_round_path(root, "proxy", 1).with_suffix(suffix))
    round1 = load_file(str(dagger_round_path(root, "proxy", 1)))
    trainer.encoder()
    trainer.all_token()
    assert read_meta(final)["config_hash"] == trainer.all_token_ckpt()[1]
    report = json.loads(report_path(final).read_text())
    assert report["dagger_round"] == 2 and "tiny" in report["dagger_learner_ds"]
    round2 = load_file(str(final))
    assert any(not torch.equal(round1[k], round2[k]) for k in round1)  # training went on

    (collection,) = trainer.dagger_data(2)  # finished: nothing is collected again
    manifest = read_manifest(collection)
    d = trainer.recipe.dagger
    assert manifest.config["agent"] == trainer.dagger_dir(2).name
    assert [e["seed"] for e in manifest.episodes] == [d.seed + 1]  # round 1 used one cycle from d.seed
    # round 2 trained on expert + round 1 + round 2 samples, in that order, over one concatenated bank
    parts = [len(trainer.samples(s)) for s in ("train", "dagger1", "dagger2")]
    assert len(trainer.samples("train+dagger")) == sum(parts) and all(parts)
    n1 = len(trainer.store("train")) + len(trainer.store("dagger1"))
    frames = trainer.samples("train+dagger").frame_index
    assert (frames[-parts[2]:] >= n1).all() and (frames[: -parts[2]] < n1).all()
    assert len(trainer.bank("train+dagger")) == n1 + len(trainer.store("dagger2"))
    # round 2's learner is round 1's model, loaded from its checkpoint
    learner, _ = build_learner((two, root, copy, None, "base", 2))
    head = learner.base.head.state_dict()
    for k, v in head.items():
        torch.testing.assert_close(v, round1[f"head.{k}"].float())
    with pytest.raises(ValueError, match="rounds 1..2"):
        trainer.store("dagger3")


def test_the_round2_pilot_trains_what_two_dagger_rounds_train(trained, tmp_path, monkeypatch):
    """scripts/pilot_dagger_round2.py's model equals the pipeline's with recipe.dagger.rounds = 2 (same
    round-2 episodes, samples in the same order, same fit, both on the pilot's 2 torch threads), so its
    numbers stand for that recipe."""
    import importlib
    import shutil
    from pathlib import Path

    from tokenbench.train.checkpoints import dagger_round_path
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer

    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2] / "scripts"))
    module = importlib.import_module("pilot_dagger_round2")
    data, w = trained
    d = Recipe.for_profile(P).dagger
    pilot_data, out = tmp_path / "pilot-data", tmp_path / "pilot"
    shutil.copytree(data, pilot_data)
    argv = ["--profile", "smoke", "--weights", str(w), "--data", str(pilot_data), "--out", str(out),
            "--episodes", str(d.episodes), "--seed", str(d.seed + 1),  # round 1 took one cycle from d.seed
            "--tracks", "tiny", "--runs", "1", "--routes", "t01", "--workers", "1"]
    with torch_threads(torch.get_num_threads()):  # the pilot sets its own thread count
        assert module.main(argv) == 0
    pilot = load_file(str(out / module.FIT_FILE))

    two = dataclasses.replace(P, train={**P.train, "dagger": {**P.train["dagger"], "rounds": 2}})
    root, copy = tmp_path / "w", tmp_path / "data"
    shutil.copytree(w, root)
    shutil.copytree(data, copy)
    final = all_token_path(root, "proxy")
    for suffix in (".safetensors", ".json"):
        shutil.move(final.with_suffix(suffix), dagger_round_path(root, "proxy", 1).with_suffix(suffix))
    trainer = Trainer(two, root, copy, None, "base", progress=False)
    with torch_threads(2):
        trainer.encoder()
        trainer.all_token()
    pipeline = load_file(str(final))
    assert pilot.keys() == pipeline.keys()
    for k in pilot:
        torch.testing.assert_close(pilot[k], pipeline[k], rtol=0, atol=0, msg=k)


def stage2_step_time_output(load_script, monkeypatch, capsys, *flags: str) -> str:
    """What scripts/stage2_step_time.py prints on the smoke profile (one timed step, one thread)."""
    module = load_script("stage2_step_time")
    argv = ["stage2_step_time.py", "--profile", "smoke", "--repeats", "1", "--threads", "1", *flags]
    monkeypatch.setattr("sys.argv", argv)
    threads = torch.get_num_threads()
    try:
        module.main()
    finally:
        torch.set_num_threads(threads)  # the script sets the process's threads
    return capsys.readouterr().out


def test_stage2_step_time_script_times_both_proxy_sizes(load_script, monkeypatch, capsys):
    """scripts/stage2_step_time.py on the smoke profile: one timed step per LLM size, the recipe's steps."""
    out = stage2_step_time_output(load_script, monkeypatch, capsys, "--ops")
    assert "aten::mm" in out  # --ops: the operator table of the base step
    lines = [line for line in out.strip().splitlines() if "proxy LLM" in line or line.startswith("profile")]
    recipe = Recipe.for_profile(P)
    steps = recipe.all_token.steps + recipe.dagger.rounds * recipe.dagger.optim.steps
    assert lines[0].startswith(f"profile smoke: stage-2 steps {steps} ")
    assert lines[1].startswith("base  proxy LLM: ") and "(1.00x base)" in lines[1]
    assert lines[2].startswith("large proxy LLM: ")


def test_stage2_step_time_script_times_the_compiled_layers(load_script, monkeypatch, capsys):
    """--compile: one more line, the base LLM with its decoder layers under torch.compile, against eager."""
    out = stage2_step_time_output(load_script, monkeypatch, capsys, "--compile")
    assert "first (compiling) step" in out
    compiled = [line for line in out.splitlines() if line.startswith("base  proxy LLM, compiled: ")]
    assert len(compiled) == 1 and "x eager); stage-2 fits" in compiled[0]


def test_speed_probe_reads_the_slope_over_the_shift_applied(load_script):
    """probe_speed_reliance.summarise: groups by the expert's plan against v, slope = d(plan)/d(input)."""
    module = load_script("probe_speed_reliance")
    v = torch.tensor([10.0, 10.0, 1.0])
    r = {"v": v, "expert": torch.tensor([6.0, 10.5, 4.0]), "model": torch.tensor([9.0, 10.0, 1.0]),
         # the plan moves by half the input shift; the third sample's minus pass is clamped at speed 0
         "plus": torch.tensor([11.5, 11.5, 2.5]), "minus": torch.tensor([8.5, 8.5, 0.5])}
    rows = {name: (n, vals) for name, n, vals in module.summarise(r, delta=3.0, margin=2.0)}
    assert rows["slowing"][0] == 1 and rows["steady"][0] == 1 and rows["speeding up"][0] == 1
    assert rows["slowing"][1] == pytest.approx([10.0, 6.0, 9.0, 0.5])
    assert rows["speeding up"][1][3] == pytest.approx(2.0 / 4.0)  # 3 up, 1 down (clamped): applied 4
    assert rows["all"][0] == 3
    wp = torch.zeros(1, 10, 2)
    wp[0, -1, 0] = 25.0
    assert float(module.planned_speed(wp)[0]) == pytest.approx(10.0)  # 25 m in 10 x 0.25 s


def test_speed_probe_script_runs_on_the_smoke_model(trained, load_script, monkeypatch, capsys):
    data, weights = trained
    module = load_script("probe_speed_reliance")
    argv = ["probe_speed_reliance.py", "--profile", "smoke", "--weights", str(weights), "--data", str(data),
            "--split", "heldout", "--threads", "1"]
    monkeypatch.setattr("sys.argv", argv)
    threads = torch.get_num_threads()
    try:
        module.main()
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    row = out.strip().splitlines()[-1]  # the last group: every sample
    name, samples, v, expert, model, slope = row.split()
    assert name == "all"
    assert int(samples) > 0 and float(v) > 0 and abs(float(slope)) < 10


def test_next_dagger_round_pilot_trains_the_pipelines_next_round(trained, load_script, tmp_path):
    """scripts/pilot_next_dagger_round.py on the smoke model (one round): round 2 through the pipeline,
    round 1 moved to its file, the source weights untouched; then its model drives."""
    import shutil

    from tokenbench.train.checkpoints import dagger_round_path, read_meta
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer

    data, weights = trained
    module = load_script("pilot_next_dagger_round")
    copy, out = tmp_path / "data", tmp_path / "pilot"
    shutil.copytree(data, copy)
    before = {p: p.stat().st_mtime_ns for p in weights.rglob("*") if p.is_file()}
    argv = ["--profile", "smoke", "--data", str(copy), "--out", str(out)]
    with torch_threads(torch.get_num_threads()):
        assert module.main(["train", "--weights", str(weights), "--workers", "1", *argv]) == 0
    assert {p: p.stat().st_mtime_ns for p in weights.rglob("*") if p.is_file()} == before
    round1 = dagger_round_path(out, "proxy", 1)
    assert round1.read_bytes() == all_token_path(weights, "proxy").read_bytes()
    two = module.next_round_profile(P)
    assert Recipe.for_profile(two).dagger.rounds == Recipe.for_profile(P).dagger.rounds + 1
    trainer = Trainer(two, out, copy, None, "base", progress=False)
    path, chash = trainer.all_token_ckpt()
    assert read_meta(path)["config_hash"] == chash  # the pipeline's own round-2 checkpoint
    record = tmp_path / "drive.json"
    with torch_threads(torch.get_num_threads()):
        assert module.main(["drive", *argv, "--track", "tiny", "--runs", "1", "--routes", "t01",
                            "--json", str(record)]) == 0
    assert json.loads(record.read_text())["complete"]
    with pytest.raises(SystemExit, match="must differ"):
        module.main(["train", "--weights", str(out), *argv])


def test_refit_last_round_pilot_refits_only_the_last_round(trained, load_script, tmp_path):
    """scripts/pilot_refit_last_round.py on the smoke model, `--set seed=1`: the last DAgger round and
    stage 3 refitted with another seed (own hashes), everything before it the source's, the source
    untouched; the refit model differs from the source's and drives."""
    from tokenbench.train.checkpoints import adapt_path, behaviour_cloning_path, read_meta
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer, with_reducer

    data, weights = trained
    module = load_script("pilot_refit_last_round")
    out = tmp_path / "pilot"
    before = {p: p.stat().st_mtime_ns for p in weights.rglob("*") if p.is_file()}
    argv = ["--profile", "smoke", "--weights", str(weights), "--data", str(data), "--out", str(out),
            "--set", "seed=1"]
    with torch_threads(torch.get_num_threads()):
        assert module.main(["train", *argv, "--reducers", "random,storm"]) == 0
    assert {p: p.stat().st_mtime_ns for p in weights.rglob("*") if p.is_file()} == before
    bc = behaviour_cloning_path(out, "proxy")
    assert bc.read_bytes() == behaviour_cloning_path(weights, "proxy").read_bytes()
    source = Trainer(P, weights, data, None, "base", progress=False)
    pilot = module.RefitTrainer(P, out, data, {"seed": 1}, progress=False)
    assert pilot.encoder_ckpt()[1] == source.encoder_ckpt()[1]
    assert pilot.all_token_ckpt()[1] != source.all_token_ckpt()[1]
    refit, shipped = all_token_path(out, "proxy"), all_token_path(weights, "proxy")
    assert read_meta(refit)["config_hash"] == pilot.all_token_ckpt()[1]
    assert read_meta(refit)["recipe"]["seed"] == 1
    a, b = load_file(str(refit)), load_file(str(shipped))
    assert a.keys() == b.keys() and any(not torch.equal(a[k], b[k]) for k in a)  # only the batches differ
    assert adapt_path(out, "proxy", "storm", P.budget).is_file()
    record = tmp_path / "drive.json"
    with torch_threads(torch.get_num_threads()):
        assert module.main(["drive", *argv, "--reducer", "random", "--track", "tiny", "--runs", "1",
                            "--json", str(record)]) == 0
    saved = json.loads(record.read_text())
    assert saved["complete"] and saved["config"]["agent_config"]["seed"] == 1
    with pytest.raises(SystemExit, match="is the source recipe"):
        module.main(["train", *argv[:-1], "seed=0"])
    # --stage3-only: the source's all-token model kept (its hash, its bytes), stage 3 refitted
    only = tmp_path / "stage3"
    argv3 = [*argv[:argv.index("--out") + 1], str(only), "--set", "seed=1", "--stage3-only"]
    with torch_threads(torch.get_num_threads()):
        assert module.main(["train", *argv3, "--reducers", "random"]) == 0
    assert all_token_path(only, "proxy").read_bytes() == shipped.read_bytes()
    kept = module.RefitTrainer(P, only, data, {"seed": 1}, False, stage3_only=True)
    assert kept.all_token_ckpt()[1] == source.all_token_ckpt()[1]
    red = with_reducer(kept.base, "random", P.budget, 1)
    assert read_meta(adapt_path(only, "proxy", "random", P.budget))["config_hash"] == kept.adapt_ckpt(red)[1]
    assert kept.adapt_ckpt(red)[1] != pilot.adapt_ckpt(red)[1]
    with pytest.raises(SystemExit, match="stage 3 uses only"):
        module.RefitTrainer(P, only, data, {"dagger": {"optim": {"lr": 0.1}}}, False, stage3_only=True)


def test_refit_pilot_collects_the_missing_data_from_the_source_model(trained, load_script, tmp_path):
    """`collect` into a data folder without DAgger episodes or features: the cloned source model drives
    the same DAgger episodes again and every frame is encoded; nothing is trained, a second call changes
    nothing, and overrides are refused."""
    import shutil

    from tokenbench.sim.dataset import read_manifest
    from tokenbench.train.trainer import Trainer

    data, weights = trained
    copy, out = tmp_path / "data", tmp_path / "pilot"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns("dagger-*", "cache"))
    module = load_script("pilot_refit_last_round")
    argv = ["collect", "--profile", "smoke", "--weights", str(weights), "--data", str(copy),
            "--out", str(out)]
    assert module.main(argv) == 0
    source = Trainer(P, weights, data, None, "base", progress=False)
    (was,) = source.dagger_data()
    (now,) = [p for p in source.dagger_dir().iterdir()]
    now = copy / now.relative_to(data)
    assert [(e["id"], e["steps"], e["ds"]) for e in read_manifest(now).episodes] == [
        (e["id"], e["steps"], e["ds"]) for e in read_manifest(was).episodes]
    caches = sorted((copy / "cache").glob("features-*.safetensors"))
    assert len(caches) == 3  # train, the DAgger round, heldout
    assert not all_token_path(out, "proxy").exists()  # trained nothing
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file()}
    assert module.main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file()} == before
    with pytest.raises(SystemExit, match="no --set"):
        module.main([*argv, "--set", "seed=1"])
    with pytest.raises(SystemExit, match="--workers 0"):
        module.main([*argv, "--workers", "0"])


def test_refit_pilot_fits_the_squared_loss_and_scores_the_twin_pairs(trained, load_script, tmp_path, capsys):
    """`--set all_token_loss=l2`: the last round refitted under the squared loss (its own hash, its
    recipe in the report); `pairs` scores that model on a twins collection as pilot_vehicle_twins.py
    scores its arms, and never overwrites a row."""
    from tokenbench.train.checkpoints import read_meta
    from tokenbench.train.threads import torch_threads

    data, weights = trained
    module, twins = load_script("pilot_refit_last_round"), load_script("pilot_vehicle_twins")
    out, collection = tmp_path / "pilot", tmp_path / "twins"
    argv = ["--profile", "smoke", "--weights", str(weights), "--data", str(data), "--out", str(out),
            "--set", "all_token_loss=l2"]
    with torch_threads(torch.get_num_threads()):
        assert module.main(["train", *argv, "--reducers", ""]) == 0
    meta = read_meta(all_token_path(out, "proxy"))
    assert meta["recipe"]["all_token_loss"] == "l2"
    assert meta["config_hash"] == module.RefitTrainer(P, out, data, {"all_token_loss": "l2"}, False
                                                      ).all_token_ckpt()[1]
    twins.main(["collect", "--profile", "smoke", "--weights", str(weights), "--out", str(collection)])
    record = tmp_path / "pairs.json"
    with pytest.raises(SystemExit, match="needs --twins"):
        module.main(["pairs", *argv])
    pairs = ["pairs", *argv, "--twins", str(collection), "--every", "1", "--json", str(record)]
    assert module.main(pairs) == 0
    row = json.loads(record.read_text())
    assert row["all_token_loss"] == "l2" and row["weights"] == str(out.resolve())
    trainer = module.RefitTrainer(P, out, data, {"all_token_loss": "l2"}, False)
    model = module.as_shipped(module.load_model(trainer, "all", P.budget)).eval()
    expected = twins.pairs_row(model, collection, "smoke", 1, 0)
    assert {k: row[k] for k in expected} == expected and row["pairs"] > 0
    with pytest.raises(SystemExit, match="never overwritten"):
        module.main(pairs)
    with pytest.raises(SystemExit, match="--offset 2"):
        module.main(["pairs", *argv, "--twins", str(collection), "--every", "2", "--offset", "2"])


def test_refit_overrides_are_parsed_and_limited(load_script):
    module = load_script("pilot_refit_last_round")
    overrides = module.refit_overrides(["seed=1", "dagger.optim.lr=2e-3", "balance=sqrt",
                                        "all_token_loss=l2"])
    assert overrides == {"seed": 1, "dagger": {"optim": {"lr": 0.002}}, "balance": "sqrt",
                         "all_token_loss": "l2"}
    assert module.refit_overrides(["keyframe_weight=5", "keyframe_ratio=0.1"]) == {
        "keyframe_weight": 5, "keyframe_ratio": 0.1}
    assert module.label(overrides) == "seed=1,dagger.optim.lr=0.002,balance=sqrt,all_token_loss=l2"
    for bad in (["data.episodes=3"], ["dagger.episodes=3"], ["seed"]):
        with pytest.raises(SystemExit):
            module.refit_overrides(bad)
    with pytest.raises(SystemExit, match="an empty refit is the source model"):
        module.main(["train", "--weights", "w", "--data", "d", "--out", "o"])


def test_refit_stage3_trains_on_transplanted_pseudo_labels(trained, load_script, tmp_path):
    """`--stage3-only --labels-from FILE`: SToRM's stage 3 on the source's all-token model with FILE's
    pseudo-labels. The source's own labels give the source's own SToRM weights (nothing else changes);
    other labels give other weights; the file enters the stage-3 hash; a wrong shape is refused."""
    from safetensors.torch import save_file

    from tokenbench.train.checkpoints import adapt_path, read_meta
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer, with_reducer

    data, weights = trained
    module = load_script("pilot_refit_last_round")
    source = Trainer(P, weights, data, None, "base", progress=False)
    own, flipped, wrong = (tmp_path / f"{name}.safetensors" for name in ("own", "flip", "bad"))
    labels = source.labels()
    save_file({"labels": labels}, str(own))
    save_file({"labels": labels.flip(1).contiguous()}, str(flipped))
    save_file({"labels": labels[:, :-1].contiguous()}, str(wrong))

    def train(out, labels_file):
        argv = ["train", "--profile", "smoke", "--weights", str(weights), "--data", str(data),
                "--out", str(out), "--stage3-only", "--labels-from", str(labels_file), "--reducers", "storm"]
        with torch_threads(torch.get_num_threads()):
            assert module.main(argv) == 0
        return load_file(str(adapt_path(out, "proxy", "storm", P.budget)))

    same, other = train(tmp_path / "own", own), train(tmp_path / "flip", flipped)
    shipped = load_file(str(adapt_path(weights, "proxy", "storm", P.budget)))
    assert same.keys() == shipped.keys() and all(torch.equal(same[k], shipped[k]) for k in same)
    assert any(not torch.equal(other[k], shipped[k]) for k in other)
    pilot = module.RefitTrainer(P, tmp_path / "flip", data, {}, False, stage3_only=True, labels_from=flipped)
    storm = with_reducer(pilot.base, "storm", P.budget, pilot.recipe.seed)
    recorded = read_meta(adapt_path(tmp_path / "flip", "proxy", "storm", P.budget))["config_hash"]
    assert recorded == pilot.adapt_ckpt(storm)[1] != source.adapt_ckpt(storm)[1]
    assert pilot.all_token_ckpt()[1] == source.all_token_ckpt()[1]
    with pytest.raises(SystemExit, match="expected"):
        train(tmp_path / "bad", wrong)
    with pytest.raises(SystemExit, match="no such file"):
        train(tmp_path / "none", tmp_path / "missing.safetensors")


def test_lateral_weight_weights_the_lateral_error_and_enters_the_hashes():
    import torch.nn.functional as F

    from tokenbench.train.hashes import adapt_hash, all_token_hash, behaviour_cloning_hash
    from tokenbench.train.objective import waypoint_loss
    from tokenbench.train.trainer import with_reducer

    pred, target = torch.randn(4, 10, 2), torch.randn(4, 10, 2)
    assert torch.equal(waypoint_loss(pred, target), F.l1_loss(pred, target))
    err = (pred - target).abs()
    assert torch.allclose(waypoint_loss(pred, target, 3.0), (err[..., 0] + 3 * err[..., 1]).mean() / 2)
    with pytest.raises(ValueError, match="lateral_weight"):
        waypoint_loss(pred, target, -1.0)
    model = build_mllm(P, "all", seed=0)
    recipe = Recipe.for_profile(P)
    weighted = dataclasses.replace(recipe, lateral_weight=3.0)
    assert behaviour_cloning_hash(model, weighted) != behaviour_cloning_hash(model, recipe)
    assert all_token_hash(model, weighted) != all_token_hash(model, recipe)
    red = with_reducer(model, "random", P.budget, 0)
    assert adapt_hash(red, weighted) != adapt_hash(red, recipe)


def test_squared_waypoint_loss_is_the_mse_and_enters_stage_2s_hashes():
    import torch.nn.functional as F

    from tokenbench.train.hashes import adapt_hash, all_token_hash, behaviour_cloning_hash, encoder_hash
    from tokenbench.train.objective import waypoint_loss
    from tokenbench.train.trainer import with_reducer

    pred, target = torch.randn(4, 10, 2), torch.randn(4, 10, 2)
    assert torch.equal(waypoint_loss(pred, target, kind="l2"), F.mse_loss(pred, target))
    sq = (pred - target).square()
    assert torch.allclose(waypoint_loss(pred, target, 3.0, "l2"), (sq[..., 0] + 3 * sq[..., 1]).mean() / 2)
    with pytest.raises(ValueError, match="l1, l2"):
        waypoint_loss(pred, target, kind="huber")
    recipe = Recipe.for_profile(P)
    with pytest.raises(ValueError, match="all_token_loss"):
        dataclasses.replace(recipe, all_token_loss="L2")
    squared = dataclasses.replace(recipe, all_token_loss="l2")
    model = build_mllm(P, "all", seed=0)
    assert encoder_hash(P, squared) == encoder_hash(P, recipe)  # stage 1 has its own loss
    assert behaviour_cloning_hash(model, squared) != behaviour_cloning_hash(model, recipe)
    assert all_token_hash(model, squared) != all_token_hash(model, recipe)
    red = with_reducer(model, "random", P.budget, 0)
    assert adapt_hash(red, squared) != adapt_hash(red, recipe)  # through the all-token model it adapts to


def test_stage_2_fits_the_recipes_waypoint_loss_and_stage_3_fits_l1(trained, tmp_path, monkeypatch):
    """`all_token_loss = "l2"` reaches every stage-2 fit (behaviour cloning, the DAgger round) and no
    stage-3 fit (the paper's l1 L_wp, the same for every reducer)."""
    import shutil

    import tokenbench.train.objective as objective
    from tokenbench.train.trainer import Trainer

    data, w = trained
    root = tmp_path / "w"
    shutil.copytree(w, root, ignore=shutil.ignore_patterns("proxy", "adapt"))  # the encoder is kept
    seen: list[str] = []
    real = objective.waypoint_loss

    def spy(pred, target, lateral_weight=1.0, kind="l1", sample_weight=None):
        seen.append(kind)
        return real(pred, target, lateral_weight, kind, sample_weight)

    monkeypatch.setattr(objective, "waypoint_loss", spy)
    squared = dataclasses.replace(P, train={**P.train, "all_token_loss": "l2"})
    trainer = Trainer(squared, root, data, None, "base", progress=False)
    assert trainer.recipe.all_token_loss == "l2"
    trainer.encoder(), trainer.all_token()
    stage2 = len(seen)
    assert stage2 > 0 and set(seen) == {"l2"}
    trainer.adapt("random", P.budget)
    assert len(seen) > stage2 and set(seen[stage2:]) == {"l1"}


def test_keyframe_weights_reach_every_stage_2_fit_and_no_stage_3_fit(trained, tmp_path, monkeypatch):
    """`keyframe_weight = 5`: behaviour cloning and the DAgger round weight their samples' waypoint
    losses (5 on a tenth of them, mean 1 under the batch draw), stage 3 weights none, and the weights
    enter stage 2's hashes (the refit pilot may override them)."""
    import shutil

    import tokenbench.train.objective as objective
    from tokenbench.train.balance import sample_weights
    from tokenbench.train.hashes import adapt_hash, all_token_hash, behaviour_cloning_hash
    from tokenbench.train.trainer import Trainer, with_reducer

    data, w = trained
    root = tmp_path / "w"
    shutil.copytree(w, root, ignore=shutil.ignore_patterns("proxy", "adapt"))  # the encoder is kept
    seen: list[torch.Tensor | None] = []
    real = objective.waypoint_loss

    def spy(pred, target, lateral_weight=1.0, kind="l1", sample_weight=None):
        seen.append(sample_weight)
        return real(pred, target, lateral_weight, kind, sample_weight)

    monkeypatch.setattr(objective, "waypoint_loss", spy)
    weighted = dataclasses.replace(P, train={**P.train, "keyframe_weight": 5.0})
    trainer = Trainer(weighted, root, data, None, "base", progress=False)
    assert trainer.recipe.keyframe_weight == 5.0 and trainer.recipe.keyframe_ratio == 0.1
    trainer.encoder(), trainer.all_token()
    stage2 = len(seen)
    assert stage2 > 0 and all(s is not None for s in seen)
    split = "train+dagger"
    samples = trainer.samples(split)
    draw = sample_weights(samples.kinds, trainer.recipe.balance)
    weights = trainer.loss_weights(split, samples, draw)
    assert weights.shape == (len(samples),)
    assert torch.isclose((weights.double() * draw).sum(), torch.tensor(1.0, dtype=torch.float64))
    assert torch.isclose(weights.max() / weights.min(), torch.tensor(5.0))
    assert int((weights == weights.max()).sum()) == int(len(samples) * 0.1)
    trainer.adapt("random", P.budget)
    assert len(seen) > stage2 and all(s is None for s in seen[stage2:])
    recipe = Recipe.for_profile(P)
    model = build_mllm(P, "all", seed=0)
    assert behaviour_cloning_hash(model, trainer.recipe) != behaviour_cloning_hash(model, recipe)
    assert all_token_hash(model, trainer.recipe) != all_token_hash(model, recipe)
    red = with_reducer(model, "random", P.budget, 0)
    assert adapt_hash(red, trainer.recipe) != adapt_hash(red, recipe)
    off = dataclasses.replace(recipe, keyframe_ratio=0.3)  # the ratio means nothing at weight 1
    assert all_token_hash(model, off) == all_token_hash(model, recipe)
    with pytest.raises(ValueError, match="keyframe"):
        dataclasses.replace(recipe, keyframe_weight=0.0)


def test_training_replicate_refits_what_the_seed_refit_pilot_refits(trained, load_script, tmp_path):
    """`ensure_trained(..., replicate=1)` refits the last DAgger round and stage 3 with seed + 1 beside
    the recipe's own checkpoints (which stay as they are): tensor for tensor what
    `scripts/pilot_refit_last_round.py --set seed=1` measured, under hashes of its own; it loads only as
    replicate 1; the recipe's own model is not it."""
    import shutil

    from tokenbench.train.checkpoints import read_meta
    from tokenbench.train.threads import torch_threads
    from tokenbench.train.trainer import Trainer

    data, weights = trained
    root = tmp_path / "w"
    shutil.copytree(weights, root)
    before = {p: p.read_bytes() for p in root.rglob("*.safetensors")}
    ensure_trained(P, ["random", "storm"], "finetune", data_dir=data, weights_dir=root, progress=False,
                   replicate=1)
    assert all(p.read_bytes() == b for p, b in before.items())
    mine = {"all": all_token_path(root, "proxy", 1), "storm": adapt_path(root, "proxy", "storm", P.budget, 1),
            "random": adapt_path(root, "proxy", "random", P.budget, 1)}
    assert all(p.is_file() and p not in before for p in mine.values())
    assert read_meta(mine["all"])["recipe"]["replicate"] == 1

    pilot = tmp_path / "pilot"
    with torch_threads(torch.get_num_threads()):
        assert load_script("pilot_refit_last_round").main(
            ["train", "--profile", "smoke", "--weights", str(weights), "--data", str(data),
             "--out", str(pilot), "--set", "seed=1", "--reducers", "random,storm"]) == 0
    theirs = {"all": all_token_path(pilot, "proxy"), "storm": adapt_path(pilot, "proxy", "storm", P.budget),
              "random": adapt_path(pilot, "proxy", "random", P.budget)}
    for name in mine:
        a, b = load_file(str(mine[name])), load_file(str(theirs[name]))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name

    own = Trainer(P, root, data, None, "base", progress=False)
    rep1 = Trainer(P, root, data, None, "base", progress=False, replicate=1)
    rep2 = Trainer(P, root, data, None, "base", progress=False, replicate=2)
    assert own.encoder_ckpt() == rep1.encoder_ckpt() and own.round_ckpt(0) == rep1.round_ckpt(0)
    assert len({own.all_token_ckpt()[1], rep1.all_token_ckpt()[1], rep2.all_token_ckpt()[1]}) == 3
    m1, m0 = load_mllm(P, "storm", weights=root, replicate=1), load_mllm(P, "storm", weights=root)
    s1, s0 = m1.state_dict(), m0.state_dict()
    assert any(not torch.equal(s1[k], s0[k]) for k in s1 if k.startswith("llm."))
    shutil.copyfile(mine["all"], all_token_path(root, "proxy", 2))  # replicate 1's file under 2's name
    with pytest.raises(CheckpointError):
        load_mllm(P, "all", weights=root, replicate=2)
    with pytest.raises(CheckpointError, match="--replicate 3"):
        load_mllm(P, "all", weights=root, replicate=3)


def test_replicate_needs_a_dagger_round_and_a_non_negative_number(trained, capsys):
    from tokenbench.train.hashes import check_replicable
    from tokenbench.train.recipe import DaggerRecipe

    with pytest.raises(ValueError, match="no DAgger round"):
        check_replicable(Recipe(dagger=DaggerRecipe(episodes=0), replicate=1))
    check_replicable(Recipe(dagger=DaggerRecipe(episodes=0)))  # the recipe's own training: fine
    with pytest.raises(ValueError, match="replicate must be >= 0"):
        Recipe(replicate=-1)
    data, weights = trained
    for command in (["train", "--profile", "smoke", "--data", str(data), "--out", str(weights)],
                    ["drive", "--profile", "smoke", "--reducer", "all", "--track", "tiny"]):
        with pytest.raises(SystemExit) as exit_:
            cli_main([*command, "--replicate", "-1"])
        assert exit_.value.code == 2 and "--replicate must be >= 0" in capsys.readouterr().err


def test_keyframe_stats_script_reports_what_the_threshold_rule_picks(trained, load_script, tmp_path, capsys):
    data, weights = trained
    module = load_script("keyframe_stats")
    record = tmp_path / "stats.json"
    argv = ["--profile", "smoke", "--weights", str(weights), "--data", str(data), "--json", str(record)]
    assert module.main(argv) == 0
    row = json.loads(record.read_text())
    n = row["keyframes"]["samples"] + row["others"]["samples"]
    assert row["keyframes"]["samples"] == int(n * 0.1) and row["split"] == "train+dagger"
    assert row["keyframes"]["copycat_l1"] > row["others"]["copycat_l1"]
    assert 0 < row["draw_share_of_keyframes"] < row["loss_share_of_keyframes"] < 1
    assert abs(sum(row["keyframes"]["kinds"].values()) - 1) < 1e-3
    with pytest.raises(SystemExit, match="never overwritten"):
        module.main(argv)
