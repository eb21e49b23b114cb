"""scripts/probe_vehicle_tokens.py: the ridge path, the episode split, the scores, one smoke run."""

import json
import math
import shutil

import pytest
import torch

from tokenbench.profiles import get_profile
from tokenbench.train import ensure_trained
from tokenbench.train.synthetic import write_synthetic_episodes


@pytest.fixture(scope="module")
def probe(load_script):
    return load_script("probe_vehicle_tokens")


def direct_ridge(x, y, x_eval, alpha):
    mean, std = x.mean(0), x.std(0).clamp(min=1e-6)
    z = ((x - mean) / std).double()
    gram = z.T @ z + alpha * torch.eye(z.shape[1], dtype=z.dtype)
    w = torch.linalg.solve(gram, z.T @ (y - y.mean()).double())
    return (((x_eval - mean) / std).double() @ w + float(y.mean())).float()


@pytest.mark.parametrize("features", [5, 80])  # the Gram form (p <= n) and the dual form (p > n)
def test_ridge_path_equals_the_direct_solve_for_every_penalty(probe, features):
    gen = torch.Generator().manual_seed(0)
    x, x_eval = torch.randn(40, features, generator=gen), torch.randn(7, features, generator=gen)
    y = torch.randn(40, generator=gen) + 3.0
    alphas = [0.1, 10.0, 1000.0]
    path = probe.ridge_path(x, y, [x_eval, x[:3]], alphas)
    assert len(path) == 3 and [p.shape for p in path[0]] == [(7,), (3,)]
    for a, preds in zip(alphas, path, strict=True):
        torch.testing.assert_close(preds[0], direct_ridge(x, y, x_eval, a), rtol=1e-4, atol=1e-4)


def test_ridge_path_recovers_a_planted_linear_target_in_both_forms(probe):
    gen = torch.Generator().manual_seed(1)
    for features in (10, 300):
        x = torch.randn(400, features, generator=gen)
        y = x[:, :3] @ torch.tensor([1.0, -2.0, 0.5]) + 1.0
        pred = probe.ridge_path(x[:200], y[:200], [x[200:]], [1e-3])[0][0]
        assert probe.r2(pred, y[200:]) > (0.999 if features == 10 else 0.5)  # dual: 200 samples, 300 dims
        assert probe.r2(torch.full_like(y[200:], float(y[:200].mean())), y[200:]) < 0.05  # the mean: ~0


def test_share_is_taken_where_the_label_slows_and_nan_where_none_does(probe):
    y = torch.tensor([0.0, 1.0, 2.0, 4.0])
    assert probe.share(y, y) == 1.0
    assert probe.share(torch.tensor([9.0, 9.0, 1.0, 2.0]), y) == pytest.approx(0.5)  # (1 + 2) / (2 + 4)
    assert math.isnan(probe.share(y, torch.zeros(4)))
    assert math.isnan(probe.r2(torch.zeros(3), torch.ones(3)))


def test_the_split_tests_on_the_fit_arms_held_out_episodes(probe, load_script):
    split = probe.split_episodes(20, 8)
    assert split["test"] == [0, 8, 16] and split["val"] == [4, 12]
    assert sorted(sum(split.values(), [])) == list(range(20))  # disjoint and covering
    held_in = load_script("pilot_vehicle_twins").held_in(range(20), 8)
    assert set(split["fit"]) | set(split["val"]) == set(held_in)  # what the fit arm trained on
    with pytest.raises(SystemExit, match="must be >= 3"):
        probe.split_episodes(20, 2)
    with pytest.raises(SystemExit, match="too few"):
        probe.split_episodes(2, 3)


def test_newest_frames_reads_the_last_frames_of_each_window(probe):
    from tokenbench.train.data import FeatureBank

    tokens = torch.arange(4 * 2 * 3, dtype=torch.float16).reshape(4, 2, 3)  # 4 frames, N = 2, D = 3
    bank = FeatureBank(tokens, torch.zeros(4, 2), torch.zeros(4, 2, 1, dtype=torch.float16))
    index = torch.tensor([[0, 1, 2], [1, 2, 3]])
    assert torch.equal(probe.newest_frames(bank, index, 1), tokens[[2, 3]].float().flatten(1))
    assert probe.newest_frames(bank, index, 3).shape == (2, 18)
    with pytest.raises(ValueError, match="frames must be in 1..3"):
        probe.newest_frames(bank, index, 4)


def synthetic_split(probe, samples, gen):
    """A Split whose expert speed is linear in the newest frame's tokens, in both parts (N = 2, D = 3)."""
    from tokenbench.train.data import FeatureBank

    w = torch.tensor([1.0, -1.0, 0.5, 2.0, 0.0, 1.5])
    banks, speed = {}, {}
    index = torch.arange(2 * samples).reshape(samples, 2)  # each sample its own two frames
    for part in probe.PARTS:
        tokens = torch.randn(2 * samples, 2, 3, generator=gen).half()
        banks[part] = FeatureBank(tokens, torch.zeros(2 * samples, 2), torch.zeros(2 * samples, 2, 1).half())
        speed[part] = tokens[index[:, -1]].float().flatten(1) @ w + 10.0
    return probe.Split(banks, {part: index for part in probe.PARTS}, speed)


def test_a_paired_linear_reader_of_a_linear_speed_reproduces_the_slow_down(probe):
    gen = torch.Generator().manual_seed(2)
    splits = {name: synthetic_split(probe, n, gen) for name, n in (("fit", 300), ("val", 100), ("test", 200))}
    rows = {r["reader"]: r for r in probe.paired_rows(splits)}
    assert list(rows) == list(probe.PAIRED_READERS)
    for name in ("twins-trained, last frame", "real-trained, last frame"):  # the map is the same in both
        assert rows[name]["test_pair_r2"] > 0.99 and rows[name]["test_share"] == pytest.approx(1.0, abs=0.02)
    assert rows["twins-trained, last 2 frames"]["dims"] == 12
    assert rows["real-trained, last frame"]["dims"] == 6


def test_fit_linear_recovers_a_planted_map_and_l1_fits_the_median(probe):
    gen = torch.Generator().manual_seed(3)
    z = torch.randn(400, 4, generator=gen)
    y = z @ torch.tensor([1.0, -0.5, 0.0, 2.0]) + 5.0
    for loss in probe.LOSSES:
        w, b = probe.fit_linear(z, y, loss, 0.0, steps=600, lr=0.05)
        assert probe.r2(z @ w + b, y) > 0.99
    # no signal in z: y is 0 in 70 % of the samples and 10 in the rest; l2 fits the mean, l1 the median
    z = torch.randn(1000, 2, generator=gen) * 1e-3
    y = torch.where(torch.arange(1000) < 700, 0.0, 10.0)
    _, b2 = probe.fit_linear(z, y, "l2", 1.0, steps=600, lr=0.05)
    _, b1 = probe.fit_linear(z, y, "l1", 1.0, steps=600, lr=0.05)
    assert float(b2) == pytest.approx(3.0, abs=0.1) and abs(float(b1)) < 0.2
    with pytest.raises(ValueError, match="unknown loss"):
        probe.reader_loss(y, y, "huber")


def test_the_loss_design_fits_both_losses_on_one_reader(probe):
    gen = torch.Generator().manual_seed(4)
    splits = {name: synthetic_split(probe, n, gen) for name, n in (("fit", 300), ("val", 100), ("test", 200))}
    rows = probe.loss_rows(splits)
    assert [r["loss"] for r in rows] == list(probe.LOSSES) and {r["dims"] for r in rows} == {6}
    for row in rows:  # a linear speed in both parts: either loss reproduces the slow-down
        assert row["test_pair_r2"] > 0.95 and row["test_share"] == pytest.approx(1.0, abs=0.05)


def test_a_smoke_run_writes_a_record_and_refuses_misaligned_twins(probe, load_script, tmp_path, capsys):
    data = write_synthetic_episodes(tmp_path / "train", episodes=4, steps=16)
    weights = ensure_trained(get_profile("smoke"), ["all"], "finetune", data_dir=data,
                             weights_dir=tmp_path / "w", progress=False)
    out = tmp_path / "out"
    write_synthetic_episodes(out / "data" / "shard0" / "real" / "tiny", episodes=6, steps=12, seed=3)
    shutil.copytree(out / "data" / "shard0" / "real", out / "data" / "shard0" / "free")  # twins = originals
    record = tmp_path / "probe.json"
    args = ["--out", str(out), "--weights", str(weights), "--profile", "smoke", "--every", "3",
            "--threads", "1", "--json", str(record)]
    probe.main(args)
    result = json.loads(record.read_text())
    assert [r["features"] for r in result["rows"]] == ["real, last frame", "real, window", "free, window"]
    assert [r["dims"] for r in result["rows"]] == [100 * 32, 2 * 100 * 32, 2 * 100 * 32]  # smoke: T = 2
    assert result["splits"]["test"]["episodes"] == 2 and result["splits"]["test"]["slows"] == 0  # y = 0
    assert result["rows"][0]["test_r2"] is None and result["rows"][0]["test_share"] is None  # no variance
    assert "| real, window |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="never overwritten"):
        probe.main(args)
    probe.main(["--table", str(record)])
    assert "share test" in capsys.readouterr().out

    paired = tmp_path / "paired.json"
    probe.main([*args[:-1], str(paired), "--design", "paired"])
    result = json.loads(paired.read_text())
    assert result["design"] == "paired"
    assert [r["reader"] for r in result["rows"]] == list(probe.PAIRED_READERS)
    assert result["rows"][0]["test_speed_r2_real"] is not None  # the speed varies; the pairs do not (y = 0)
    assert "| twins-trained, last frame |" in capsys.readouterr().out

    probe.main([*args[:-1], str(tmp_path / "loss.json"), "--design", "loss"])
    assert "| l1, twins-trained, last frame |" in capsys.readouterr().out

    compact = tmp_path / "compact.json"
    probe.main([*args[:-1], str(compact), "--design", "compact"])
    result = json.loads(compact.read_text())
    assert result["encoder"] is None
    assert [r.get("features", r.get("reader")) for r in result["rows"]] == [
        "real, last frame", "free, last frame", "twins-trained, last frame"]
    printed = capsys.readouterr().out
    assert "| free, last frame |" in printed and "| twins-trained, last frame |" in printed
    assert printed.count("Test:") == 1
    # the compact rows are the other designs' rows of the same name, number for number
    twins_row = json.loads(paired.read_text())["rows"][0]
    assert {k: v for k, v in result["rows"][2].items() if k != "seconds"} == {
        k: v for k, v in twins_row.items() if k != "seconds"}

    encoder = tmp_path / "enc.safetensors"
    load_script("fit_encoder").fit_encoder(data, encoder, "smoke", steps=2, seed=5, progress=False)
    swapped = tmp_path / "swapped.json"
    probe.main([*args[:-1], str(swapped), "--design", "compact", "--encoder", str(encoder)])
    result_swapped = json.loads(swapped.read_text())
    assert result_swapped["encoder"]["steps"] == 2 and result_swapped["encoder"]["seed"] == 5
    assert result_swapped["rows"][2]["test_speed_r2_real"] != result["rows"][2]["test_speed_r2_real"]
    with pytest.raises(SystemExit, match="not an encoder of profile"):
        all_token = weights / "proxy" / "all-token.safetensors"
        probe.main([*args[:-2], "--design", "compact", "--encoder", str(all_token)])

    shutil.rmtree(out / "data" / "shard0" / "free")
    write_synthetic_episodes(out / "data" / "shard0" / "free" / "tiny", episodes=6, steps=12, seed=4)
    with pytest.raises(SystemExit, match="differ in ids or lengths"):
        probe.main([*args[:-2]])
