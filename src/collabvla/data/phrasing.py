"""Phrasing helpers shared by the text the training data is made of (``rationales``, ``reflection``, ``scene_qa``).

Every random choice goes through ``pick``, one ``rng.integers`` draw per call, so a dataset built from a seed
makes the same draws in the same order whichever module phrases the text.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np

from collabvla.sim.layout import join_names

T = TypeVar("T")

NUMBERS = {2: "two", 3: "three", 4: "four", 5: "five"}


def pick(rng: np.random.Generator, options: Sequence[T]) -> T:
    """One of ``options``, uniformly (one draw of ``rng``)."""
    return options[int(rng.integers(len(options)))]


def capitalise(text: str) -> str:
    """``text`` with its first letter upper case (the rest untouched, unlike ``str.capitalize``)."""
    return text[0].upper() + text[1:]


def say(rng: np.random.Generator, templates: Sequence[str], **values: object) -> str:
    """One of ``templates`` (``pick``), filled with ``values``, capitalised."""
    return capitalise(pick(rng, templates).format(**values))


def clause(text: str) -> str:
    """``text`` (a plan, a subgoal) ready to sit inside a sentence: no outer spaces, no final full stop."""
    return text.strip().rstrip(".")


def number_word(n: int) -> str:
    """A count as a word: "one" to "five", larger counts in digits."""
    return "one" if n == 1 else NUMBERS.get(n, str(n))


def join_and(names: Sequence[str]) -> str:
    """'a', 'a and b', 'a, b and c' (``collabvla.sim.layout.join_names`` is the "or" of questions)."""
    return join_names(list(names), conj="and")


__all__ = ["NUMBERS", "capitalise", "clause", "join_and", "join_names", "number_word", "pick", "say"]
