"""`Reference.segment` and `Reference.entry_direction` on the hand-made reference of
tests/conftest.py (``hand_reference``: its segments and their entries are listed there)."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("t, segment", [(0.0, 0), (0.999, 0), (1.0, 1), (2.5, 2), (4.2, 5), (6.5, 6)])
def test_segment_holds_t_from_its_start(hand_reference, t, segment):
    assert int(hand_reference.segment(t)) == segment


@pytest.mark.parametrize("t, direction", [(0.5, 0), (1.0, -1), (1.5, -1), (2.5, -1), (3.2, 1), (3.7, 0), (4.2, 1)])
def test_entry_direction_is_the_sign_of_the_jump_or_else_of_the_slope(hand_reference, t, direction):
    assert float(hand_reference.entry_direction(t)) == direction
