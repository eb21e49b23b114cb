"""Instruction-kind balancing of the training batches (tokenbench/train/balance.py, loop.batches)."""

from collections import Counter
from pathlib import Path

import pytest
import torch

from tokenbench.model.text import SentencePieceTokenizer
from tokenbench.sim.dataset import load_episodes
from tokenbench.train.balance import sample_weights
from tokenbench.train.data import FrameStore, SampleSet
from tokenbench.train.loop import batches


def test_sqrt_weights_draw_each_kind_in_proportion_to_the_root_of_its_count():
    kinds = ["follow"] * 900 + ["turn"] * 100
    w = sample_weights(kinds, "sqrt")
    assert w is not None and w.shape == (1000,)
    assert float(w.sum()) == pytest.approx(1.0)
    share = {k: float(w[[i for i, x in enumerate(kinds) if x == k]].sum()) for k in ("follow", "turn")}
    # sqrt(900) : sqrt(100) = 3 : 1
    assert share["follow"] / share["turn"] == pytest.approx(3.0)
    assert sample_weights(kinds, "none") is None
    balanced = sample_weights(kinds, "kind")
    assert float(balanced[:900].sum()) == pytest.approx(0.5)
    assert float(balanced[900:].sum()) == pytest.approx(0.5)


def test_unknown_balancing_is_refused():
    with pytest.raises(ValueError, match="unknown sample balancing"):
        sample_weights(["a"], "inverse")


def test_weighted_batches_follow_the_weights_and_are_seeded():
    kinds = ["follow"] * 900 + ["turn"] * 100
    w = sample_weights(kinds, "sqrt")
    drawn = torch.cat(list(batches(1000, 64, 200, seed=3, weights=w)))
    turn_share = float((drawn >= 900).double().mean())
    assert turn_share == pytest.approx(0.25, abs=0.02)  # 1 / (3 + 1); uniform would give 0.10
    again = torch.cat(list(batches(1000, 64, 200, seed=3, weights=w)))
    assert torch.equal(drawn, again)
    with pytest.raises(ValueError, match="weights must be"):
        next(iter(batches(10, 4, 1, seed=0, weights=torch.ones(9))))


def test_samples_record_the_kind_of_the_instruction_shown(tmp_path: Path):
    from tokenbench.train.synthetic import write_synthetic_episodes

    episodes = load_episodes(write_synthetic_episodes(tmp_path / "data", episodes=2, steps=6))
    store = FrameStore.from_episodes(episodes)
    tok = SentencePieceTokenizer()
    s = SampleSet.build(store, frames=2, frame_stride=1, sample_stride=1, tokenizer=tok, text_tokens=16)
    expected = []
    for ep in episodes:
        info = ep.meta.get("instruction_info") or []
        for step in range(ep.steps):
            shown = int(ep.arrays["instruction_index"][step])
            expected.append(info[shown]["kind"] if shown < len(info) else "")
    assert s.kinds == expected
    assert s.subset(torch.tensor([1, 0])).kinds == [expected[1], expected[0]]
    assert Counter(SampleSet.concat(s, s, len(store)).kinds) == Counter(expected * 2)
