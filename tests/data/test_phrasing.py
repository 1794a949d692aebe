"""The shared phrasing helpers: one draw per pick, and the words they make."""

from __future__ import annotations

import numpy as np

from collabvla.data.phrasing import capitalise, clause, join_and, number_word, pick, say
from collabvla.sim.layout import join_names


def test_pick_makes_one_integers_draw_per_call():
    options = ("a", "b", "c", "d")
    rng, ref = np.random.default_rng(5), np.random.default_rng(5)
    assert [pick(rng, options) for _ in range(20)] == [options[int(ref.integers(4))] for _ in range(20)]
    assert rng.random() == ref.random()  # the streams are still in step


def test_say_fills_and_capitalises_only_the_first_letter():
    assert say(np.random.default_rng(0), ("the {name} of NASA",), name="cup") == "The cup of NASA"
    assert capitalise("iPhone") == "IPhone" and clause("  pick up the cup.. ") == "pick up the cup"


def test_numbers_and_lists():
    assert [number_word(n) for n in (1, 2, 5, 6, 12)] == ["one", "two", "five", "6", "12"]
    assert [join_and(n) for n in (["a"], ["a", "b"], ["a", "b", "c"])] == ["a", "a and b", "a, b and c"]
    assert join_names(["a", "b", "c"]) == "a, b or c"
