"""Collab-Sim family ``stack_item`` (Fetch; paper Table 2, "Stack Item").

Stack one item on another (resting on its top, released, still). Items are blocks (4 cm cubes) and sponges
(7 x 4.4 x 3 cm), whose flat tops carry one another. Variants:

* basic: "stack the red block on the blue sponge".
* long_horizon: a tower of three ("stack the red block on the blue sponge, then stack the green block on the
  red block"), in half the episodes followed by a second stack ("..., then stack the blue block on the yellow
  sponge"); every level must still stand at the end. (Towers of four fell too often under the demo noise.)
* ambiguous, kind "which" (start): two blocks of the moved kind in different colours, the instruction names only
  the kind ("stack the block on the blue sponge"); kind "where" (after the grasp): two bases of one kind, the
  instruction names only that ("stack the red block on the sponge").
* clutter: basic plus two or three distractors (cans, apples).

Expert: ``collabvla.sim.experts_fetch.FetchPickPlaceExpert`` (``on`` subgoals).
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.catalogue import CATEGORIES, object_name
from collabvla.sim.experts_fetch import FetchPickPlaceExpert
from collabvla.sim.fetch import ROBOT, FetchTableEnv, layout_objects, pick_distractors
from collabvla.sim.layout import join_names
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal

STACKABLE = ("block", "sponge")
DISTRACTORS = ("can", "apple")
STEPS_PER_SUBGOAL = 60
ASK_STEPS = 10


def _draw(rng: np.random.Generator, k: int, taken: set[str], category: str | None = None) -> list[tuple[str, str]]:
    """``k`` distinct stackable (category, colour) pairs, of ``category`` if given, not in ``taken``."""
    out: list[tuple[str, str]] = []
    while len(out) < k:
        cat = category or STACKABLE[int(rng.integers(len(STACKABLE)))]
        colours = CATEGORIES[cat].colours
        colour = colours[int(rng.integers(len(colours)))]
        if object_name(colour, cat) not in taken:
            taken.add(object_name(colour, cat))
            out.append((cat, colour))
    return out


def sample_stack_script(variant: str, seed: int) -> HiddenScript:
    """The hidden script of one ``stack_item`` episode (see the module docstring)."""
    rng = np.random.default_rng(seed)
    facts: dict[str, str] = {}
    ambiguity = None
    taken: set[str] = set()
    n_distractors = 0
    if variant in ("basic", "clutter"):
        (bc, bcol), = _draw(rng, 1, taken)
        (tc, tcol), = _draw(rng, 1, taken, "block")
        base, top = object_name(bcol, bc), object_name(tcol, tc)
        entries = [(bc, bcol, "receptacle"), (tc, tcol, "item")]
        subgoals = [Subgoal("on", top, base, f"stack the {top} on the {base}")]
        instruction = goal = subgoals[0].text
        if variant == "clutter":
            n_distractors = int(rng.integers(2, 4))
    elif variant == "long_horizon":
        # two subgoals: a tower of three; three: that tower, then one more block on a second base
        n = int(rng.choice([2, 3]))
        (bc, bcol), = _draw(rng, 1, taken)
        blocks = _draw(rng, 2, taken, "block")
        entries = [(bc, bcol, "receptacle")] + [(c, col, "item") for c, col in blocks]
        levels = [object_name(bcol, bc)] + [object_name(col, c) for c, col in blocks]
        pairs = [(levels[1], levels[0]), (levels[2], levels[1])]
        if n == 3:
            (b2c, b2col), = _draw(rng, 1, taken, "sponge")
            (t2c, t2col), = _draw(rng, 1, taken, "block")
            entries += [(b2c, b2col, "receptacle"), (t2c, t2col, "item")]
            pairs.append((object_name(t2col, t2c), object_name(b2col, b2c)))
        subgoals = [Subgoal("on", top, base, f"stack the {top} on the {base}") for top, base in pairs]
        instruction = ", then ".join(sg.text for sg in subgoals)
        facts["order"] = "first the " + ", then the ".join(top for top, _ in pairs)
        goal = instruction
    elif variant == "ambiguous":
        kind = str(rng.choice(["which", "where"]))
        if kind == "which":
            (bc, bcol), = _draw(rng, 1, taken, "sponge")
            base = object_name(bcol, bc)
            tops = [object_name(col, c) for c, col in _draw(rng, 2, taken, "block")]
            entries = [(bc, bcol, "receptacle")] + [("block", t.split()[0], "item") for t in tops]
            top = tops[int(rng.integers(2))]
            subgoals = [Subgoal("on", top, base, f"stack the {top} on the {base}")]
            instruction = f"stack the block on the {base}"
            facts["which_object"] = f"the {top}"
            ambiguity = Ambiguity("which", 0, "start", tops, top,
                                  f"Which block should I stack: the {join_names(tops)}?", f"the {top}")
        else:
            bases = [object_name(col, c) for c, col in _draw(rng, 2, taken, "sponge")]
            (tc, tcol), = _draw(rng, 1, taken, "block")
            top = object_name(tcol, tc)
            entries = [("sponge", b.split()[0], "receptacle") for b in bases] + [(tc, tcol, "item")]
            base = bases[int(rng.integers(2))]
            subgoals = [Subgoal("on", top, base, f"stack the {top} on the {base}")]
            instruction = f"stack the {top} on the sponge"
            facts["where"] = f"on the {base}"
            ambiguity = Ambiguity("where", 0, "place", bases, base,
                                  f"Which sponge should I stack the {top} on: the {join_names(bases)}?",
                                  f"on the {base}")
        goal = subgoals[0].text
    else:
        raise ValueError(f"unknown variant {variant!r}")
    entries += [(c, col, "distractor") for c, col in pick_distractors(rng, n_distractors, DISTRACTORS, taken)]
    objects = layout_objects(rng, entries)
    scene = f"a table with {', '.join(o.name for o in objects)}"
    return HiddenScript(task="stack_item", variant=variant, seed=seed, robot=ROBOT, scene=scene, objects=objects,
                        goal=goal, instruction=instruction, subgoals=subgoals, facts=facts, ambiguity=ambiguity,
                        max_steps=STEPS_PER_SUBGOAL * len(subgoals) + (ASK_STEPS if ambiguity else 0))


class StackItemEnv(FetchTableEnv):
    task_name = "stack_item"

    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        return sample_stack_script(variant, seed)


ENV = StackItemEnv
EXPERT = FetchPickPlaceExpert
