"""The instruction probe's text swap."""

from tokenbench.train.instruction_probe import swap_sides


def test_left_and_right_are_exchanged_and_nothing_else():
    assert swap_sides("Turn left, then keep right.") == "Turn right, then keep left."
    assert swap_sides("Go straight on.") == "Go straight on."
    assert swap_sides(swap_sides("Take a left at the junction.")) == "Take a left at the junction."
