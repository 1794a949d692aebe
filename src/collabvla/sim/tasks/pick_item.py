"""Collab-Sim family ``pick_item`` (Fetch; paper Table 2, "Pick Item").

Pick up an everyday item (can, block, sponge, apple) and hold it up. Variants:

* basic: one item: "pick up the red can".
* long_horizon: two or three items picked in turn, each put back down before the next; the last one is held
  up at the end: "pick up the red can and put it down, then pick up the blue block".
* ambiguous: two or three items of one category in different colours; the instruction names the category
  only ("pick up the can"), the expert asks which one at the start.
* clutter: the item among two or three distractors of other categories.

Expert: ``collabvla.sim.experts_fetch.FetchPickPlaceExpert``.
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.catalogue import object_name
from collabvla.sim.experts_fetch import FetchPickPlaceExpert
from collabvla.sim.fetch import FETCH_ITEMS, ROBOT, FetchTableEnv, layout_objects, pick_distractors
from collabvla.sim.layout import distinct_colours, join_names
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal

STEPS_PER_SUBGOAL = 60
ASK_STEPS = 10


def sample_pick_script(variant: str, seed: int) -> HiddenScript:
    """The hidden script of one ``pick_item`` episode (see the module docstring)."""
    rng = np.random.default_rng(seed)
    facts: dict[str, str] = {}
    ambiguity = None
    if variant in ("basic", "clutter"):
        cat = FETCH_ITEMS[int(rng.integers(len(FETCH_ITEMS)))]
        colour = distinct_colours(rng, cat, 1)[0]
        item = object_name(colour, cat)
        entries = [(cat, colour, "item")]
        if variant == "clutter":
            others = tuple(c for c in FETCH_ITEMS if c != cat)
            entries += [(c, col, "distractor") for c, col in pick_distractors(rng, int(rng.integers(2, 4)), others,
                                                                             {item})]
        subgoals = [Subgoal("lifted", item, None, f"pick up the {item}")]
        instruction = goal = subgoals[0].text
    elif variant == "long_horizon":
        n = int(rng.choice([2, 3]))
        cats = [FETCH_ITEMS[i] for i in rng.choice(len(FETCH_ITEMS), size=n, replace=False)]
        entries = [(c, distinct_colours(rng, c, 1)[0], "item") for c in cats]
        items = [object_name(col, c) for c, col, _ in entries]
        subgoals = [Subgoal("lifted", it, None, f"pick up the {it}", persistent=(i == n - 1))
                    for i, it in enumerate(items)]
        instruction = ", then ".join([f"pick up the {it} and put it down" for it in items[:-1]]
                                     + [f"pick up the {items[-1]}"])
        facts["order"] = "first the " + ", then the ".join(items)
        goal = instruction
    elif variant == "ambiguous":
        cat = FETCH_ITEMS[int(rng.integers(len(FETCH_ITEMS)))]
        n = int(rng.choice([2, 3]))
        colours = distinct_colours(rng, cat, n)
        items = [object_name(c, cat) for c in colours]
        entries = [(cat, c, "item") for c in colours]
        true_item = items[int(rng.integers(n))]
        subgoals = [Subgoal("lifted", true_item, None, f"pick up the {true_item}")]
        instruction = f"pick up the {cat}"
        facts["which_object"] = f"the {true_item}"
        ambiguity = Ambiguity("which", 0, "start", items, true_item,
                              f"Which {cat} should I pick up: the {join_names(items)}?", f"the {true_item}")
        goal = subgoals[0].text
    else:
        raise ValueError(f"unknown variant {variant!r}")
    objects = layout_objects(rng, entries)
    scene = f"a table with {', '.join(o.name for o in objects)}"
    return HiddenScript(task="pick_item", variant=variant, seed=seed, robot=ROBOT, scene=scene,
                        objects=objects, goal=goal, instruction=instruction, subgoals=subgoals, facts=facts,
                        ambiguity=ambiguity,
                        max_steps=STEPS_PER_SUBGOAL * len(subgoals) + (ASK_STEPS if ambiguity else 0))


class PickItemEnv(FetchTableEnv):
    task_name = "pick_item"

    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        return sample_pick_script(variant, seed)


ENV = PickItemEnv
EXPERT = FetchPickPlaceExpert
