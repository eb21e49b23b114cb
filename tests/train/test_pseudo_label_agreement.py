"""scripts/pseudo_label_agreement.py: concentration and agreement of pseudo-label sets, against oracles."""

import math

import pytest
import torch
from safetensors.torch import save_file


def test_concentration_of_uniform_and_one_hot_labels(load_script):
    module = load_script("pseudo_label_agreement")
    uniform = torch.full((3, 12), 1 / 12)
    row = module.concentration(uniform, budget=3, frames=2)
    assert row["top_mass"] == pytest.approx(0.25) and row["entropy"] == pytest.approx(math.log(12))
    assert row["frame0"] == pytest.approx(0.5) and row["frame1"] == pytest.approx(0.5)
    one_hot = torch.zeros(3, 12)
    one_hot[:, 11] = 1.0  # all mass on the newest frame's last token
    row = module.concentration(one_hot, budget=3, frames=2)
    assert row["top_mass"] == pytest.approx(1.0) and row["entropy"] == pytest.approx(0.0, abs=1e-6)
    assert row["frame1"] == pytest.approx(1.0)


def test_agreement_of_equal_reversed_and_disjoint_rankings(load_script):
    module = load_script("pseudo_label_agreement")
    a = torch.rand(5, 20)
    assert torch.allclose(module.spearman(a, a), torch.ones(5, dtype=torch.double))
    assert torch.allclose(module.spearman(a, -a), -torch.ones(5, dtype=torch.double))
    assert torch.equal(module.top_overlap(a, a, 4), torch.ones(5, dtype=torch.double))
    ramp = torch.arange(20.0).expand(5, 20)
    assert torch.equal(module.top_overlap(ramp, -ramp, 4), torch.zeros(5, dtype=torch.double))
    shifted = ramp.roll(2, dims=1)  # top-4 of ramp: 16..19; of shifted: 14..17 -> overlap 2 of 4
    assert torch.equal(module.top_overlap(ramp, shifted, 4), torch.full((5,), 0.5, dtype=torch.double))


def test_script_prints_a_row_per_file_and_refuses_other_sample_sets(load_script, tmp_path, capsys):
    module = load_script("pseudo_label_agreement")
    paths = {}
    for name, rows in (("a", 4), ("b", 4), ("c", 3)):
        paths[name] = tmp_path / f"{name}.safetensors"
        save_file({"labels": torch.softmax(torch.randn(rows, 12), 1)}, str(paths[name]))
    assert module.main([f"a={paths['a']}", f"b={paths['b']}", "--budget", "3", "--frames", "2"]) == 0
    out = capsys.readouterr().out
    assert "4 samples x 12 tokens" in out and "spearman_median" in out
    with pytest.raises(SystemExit, match="different sample sets"):
        module.main([f"a={paths['a']}", f"c={paths['c']}", "--budget", "3", "--frames", "2"])
    with pytest.raises(SystemExit, match="do not fit"):
        module.main([f"a={paths['a']}", "--budget", "3", "--frames", "5"])
    with pytest.raises(SystemExit, match="NAME=FILE"):
        module.main([str(paths["a"])])
