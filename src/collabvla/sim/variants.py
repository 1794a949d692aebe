"""Episode variants (paper Sec. 4): ``long_horizon`` 50%, ``ambiguous`` 30%, ``clutter`` 20%, plus ``basic``.

* ``basic``: one subgoal, no distractors, a fully specified instruction (training and debugging).
* ``long_horizon``: two or three chained subgoals in one instruction.
* ``ambiguous``: two or more plausible objects (or targets); the instruction leaves out which — the hidden
  script knows, and the expert asks at the decision point.
* ``clutter``: distractor objects of other categories.
* ``mix``: each episode draws one of the three paper variants by the paper's proportions, from its seed.

Pure Python.
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.names import VARIANT_WEIGHTS, VARIANTS

MIX = "mix"
VARIANT_CHOICES: tuple[str, ...] = VARIANTS + (MIX,)


def check_variant(variant: str) -> str:
    """Return ``variant`` if known, else raise a ValueError listing the valid ones."""
    if variant not in VARIANT_CHOICES:
        raise ValueError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANT_CHOICES)}")
    return variant


def resolve_variant(variant: str, seed: int) -> str:
    """The concrete variant of an episode: ``variant`` itself, or for ``mix`` a draw seeded by ``seed``.

    The draw uses its own generator (``seed`` mixed with a constant) so that it does not consume the
    numbers the scene layout is drawn from.
    """
    check_variant(variant)
    if variant != MIX:
        return variant
    names = list(VARIANT_WEIGHTS)
    p = np.array([VARIANT_WEIGHTS[n] for n in names], dtype=float)
    rng = np.random.default_rng([int(seed), 0x5EED])
    return names[int(rng.choice(len(names), p=p / p.sum()))]
