"""scripts/probe_storm_selection.py: the selections that separate SToRM's supervision, fit and output."""

import numpy as np
import pytest
import torch

from reducers import Context
from reducers.api import frame_budgets
from tokenbench.model.build import build_mllm
from tokenbench.sim.spec import SENSORS
from tokenbench.train.pseudo_labels import pseudo_labels


@pytest.fixture(scope="module")
def probe(load_script):
    return load_script("probe_storm_selection")


@pytest.fixture(scope="module")
def smoke_models():
    return build_mllm("smoke", "all", seed=0), build_mllm("smoke", "storm-anchors", seed=1)


def per_frame_sets(index: torch.Tensor, T: int, N: int) -> list[set[int]]:
    return [{int(i) % N for i in index if int(i) // N == t} for t in range(T)]


@pytest.mark.parametrize("end", ["top", "bottom"])
def test_label_select_keeps_each_frames_extreme_labels(probe, end):
    g = torch.Generator().manual_seed(0)
    tokens, labels = torch.randn(2, 600, 8, generator=g), torch.rand(2, 600, generator=g)
    red = probe.LabelSelect(120, end=end, dim=8, frames=6, tokens_per_frame=100)
    ctx = Context(T=6, N=100, pseudo_labels=labels)
    out = red.reduce(tokens, ctx)
    assert out.shape == (2, 120, 8)
    assert torch.equal(out, tokens.gather(1, ctx.source_index.unsqueeze(-1).expand(-1, -1, 8)))
    for b in range(2):
        frames = labels[b].view(6, 100)
        chosen = frames.topk(20, largest=end == "top").indices
        assert per_frame_sets(ctx.source_index[b], 6, 100) == [set(c.tolist()) for c in chosen]
        assert torch.equal(ctx.source_index[b], ctx.source_index[b].sort().values)


def test_label_select_refuses_a_missing_label_or_end(probe):
    red = probe.LabelSelect(120, dim=8, frames=6, tokens_per_frame=100)
    with pytest.raises(ValueError, match="pseudo_labels"):
        red.reduce(torch.randn(1, 600, 8), Context(T=6, N=100))
    with pytest.raises(ValueError, match="end"):
        probe.LabelSelect(120, end="middle", dim=8, frames=6, tokens_per_frame=100)


def test_predictor_select_keeps_storm_anchors_tokens_raw(probe, smoke_models):
    storm = smoke_models[1].reducer
    tokens = torch.randn(3, storm.frames * storm.tokens_per_frame, storm.dim)
    ctx_storm, ctx_probe = Context(T=storm.frames, N=100), Context(T=storm.frames, N=100)
    normed = storm.reduce(tokens, ctx_storm)
    raw = probe.PredictorSelect(storm).reduce(tokens, ctx_probe)
    assert torch.equal(ctx_probe.source_index, ctx_storm.source_index)  # the same selection
    picked = tokens.gather(1, ctx_probe.source_index.unsqueeze(-1).expand(-1, -1, storm.dim))
    assert torch.equal(raw, picked)  # ... of the raw tokens
    assert torch.allclose(normed, storm.input_norm(picked), atol=1e-6)  # storm-anchors passes them normed


def test_overlap_and_spearman_bounds(probe):
    labels = torch.rand(4, 600, generator=torch.Generator().manual_seed(3))
    assert probe.top_overlap(labels, labels, 6, 100, 120) == 1.0
    assert probe.top_overlap(-labels, labels, 6, 100, 120) == 0.0
    assert torch.allclose(probe.spearman(labels, labels), torch.ones(4))
    assert torch.allclose(probe.spearman(-labels, labels), -torch.ones(4))
    assert probe.top_per_frame_mass(torch.ones(2, 600), 6, 100, 120) == pytest.approx(0.2)


def test_variant_models_share_the_all_token_model_and_differ_in_the_reducer(probe, smoke_models):
    all_token, storm_anchors = smoke_models
    for variant in probe.VARIANTS:
        model = probe.variant_model(variant, all_token, storm_anchors)
        assert model.projector is all_token.projector and model.head is all_token.head
        assert model.llm is all_token.llm and model.encoder is all_token.encoder
        assert model.reducer.budget == storm_anchors.reducer.budget
    assert probe.variant_model("storm-anchors", all_token, storm_anchors).reducer is storm_anchors.reducer
    with pytest.raises(SystemExit, match="unknown variant"):
        probe.variant_model("label-middle", all_token, storm_anchors)


def test_labelled_driver_selects_by_this_steps_labels(probe, smoke_models):
    all_token, storm_anchors = smoke_models
    g = np.random.default_rng(0)
    steps = [(g.integers(0, 256, SENSORS.rgb_shape, dtype=np.uint8),
              (g.random(SENSORS.bev_shape) < 0.2).astype(np.uint8) * 255, 5.0 + i) for i in range(3)]
    text = "turn left at the next intersection"
    outputs = {}
    for end in ("top", "bottom"):
        model = probe.variant_model(f"label-{end}", all_token, storm_anchors)
        driver = probe.LabelledDriver(model, all_token, "visible", "sum1")
        driver.reset()
        outputs[end] = [driver.step(rgb, bev, speed, text) for rgb, bev, speed in steps]
        # the last step by hand: the window the driver buffered, labelled by an all-token pass
        window = driver.inner.history.window()
        ids, mask = driver.inner._ids, driver.inner._mask
        labels = pseudo_labels(all_token, window, ids, mask, "visible", "sum1")
        expected = model.forward_tokens(window, ids, mask, pseudo_labels=labels)[0].detach().numpy()
        np.testing.assert_allclose(outputs[end][-1], expected, rtol=1e-5, atol=1e-6)
        assert all(o.shape == (10, 2) and np.isfinite(o).all() for o in outputs[end])
    assert not np.allclose(outputs["top"][-1], outputs["bottom"][-1])  # the labels decide the tokens
    budgets = frame_budgets(storm_anchors.reducer.budget, all_token.frames)
    assert sum(budgets) == storm_anchors.reducer.budget


def test_fit_to_labels_and_label_prior(probe):
    g = torch.Generator().manual_seed(4)
    fixed = torch.rand(1, 600, generator=g)
    labels = fixed + 0.01 * torch.rand(8, 600, generator=g)
    labels = labels / labels.sum(1, keepdim=True)
    perfect = probe.fit_to_labels(labels, labels, 6, 100, 120)
    assert perfect["top_overlap"] == 1.0 and perfect["score_l1"] == 0.0
    assert perfect["spearman_median"] == pytest.approx(1.0)
    assert perfect["score_l1_constant"] > 0
    prior = probe.label_prior(labels, 6, 100, 120)  # nearly one fixed map
    assert prior["prior_top_overlap"] > 0.8 and prior["prior_spearman_median"] > 0.9
    assert sum(prior["frame_mass"]) == pytest.approx(1.0, abs=1e-3)
    assert len(prior["newest_frame_map"]) == 10 and len(prior["newest_frame_map"][0]) == 10


def test_variant_models_with_own_heads_copy_them(probe, smoke_models):
    all_token, storm_anchors = smoke_models
    model = probe.variant_model("label-top", all_token, storm_anchors, own_heads=True)
    assert model.projector is not all_token.projector and model.head is not all_token.head
    assert torch.equal(model.head.net[0].weight, all_token.head.net[0].weight)
    assert model.llm is all_token.llm


def test_finetune_drive_needs_the_adapted_heads(probe, tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", ["probe", "drive", "--out", str(tmp_path), "--variant", "label-top",
                                     "--track", "tiny", "--protocol", "finetune"])
    with pytest.raises(SystemExit, match="train --out"):
        probe.main()
    monkeypatch.setattr("sys.argv", ["probe", "drive", "--out", str(tmp_path), "--variant",
                                     "predictor-top", "--track", "tiny", "--protocol", "finetune"])
    with pytest.raises(SystemExit, match="adapts label-top, label-bottom"):
        probe.main()


def test_refitted_variants_drive_only_finetuned_and_need_their_refit(probe, tmp_path, monkeypatch):
    base = ["probe", "drive", "--out", str(tmp_path), "--variant", "storm-scaled", "--track", "tiny"]
    monkeypatch.setattr("sys.argv", base)
    with pytest.raises(SystemExit, match="--protocol finetune"):
        probe.main()
    monkeypatch.setattr("sys.argv", [*base, "--protocol", "finetune"])
    with pytest.raises(SystemExit, match="refit --out"):
        probe.main()
    assert set(probe.SCALED.values()) == {"storm", "storm-anchors"}
    assert probe.refit_scale("storm-refit", 6, 100) == 1.0  # the control: scale as shipped
    assert probe.refit_scale("storm-scaled", 6, 100) == 1 / 600


def test_predictor_fits_resume_and_never_overwrite(probe, tmp_path, monkeypatch):
    import json

    (tmp_path / "predictor-fits.json").write_text(json.dumps({name: {} for name in probe.PREDICTOR_FITS}))
    monkeypatch.setattr("sys.argv", ["probe", "fit", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="holds every fit"):
        probe.main()
    assert probe.PREDICTOR_FITS["mean1"] == ("mean1", 150)  # the conditioned fit: 150 steps, as stage 3
