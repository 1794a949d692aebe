"""Collab-Sim family ``stack_block`` (Panda standing in for WidowX; paper Table 2).

Stack one 4 cm block on another. Variants:

* basic: two blocks: "stack the red block on the blue block".
* long_horizon: a tower of three blocks, two chained subgoals, each block on the previous one: "stack the
  green block on the red block, then the blue block on the green block". (A four-block tower, three
  subgoals, fell too often under the waypoint expert: 7-8 of 10 seeds.)
* ambiguous, kind "which" (start): three blocks, the instruction names only the base ("stack a block on the
  red block"); kind "where" (after the grasp): the instruction names only the block to move ("stack the red
  block on another block").
* clutter: basic plus two to four distractors of other categories.

Expert: ``collabvla.sim.experts_panda.PickPlaceExpert``.
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.catalogue import object_name
from collabvla.sim.experts_panda import PickPlaceExpert
from collabvla.sim.layout import distinct_colours, join_names
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal
from collabvla.sim.tasks._panda_place import (
    ASK_STEPS,
    STEPS_PER_SUBGOAL,
    PandaPlaceEnv,
    build_objects,
    sample_distractors,
)

TASK = "stack_block"


# The Panda hand is ~20 cm wide across its fingers (world y) and ~6 cm deep (x); once the tower is two blocks
# high, the hand grasping a block beside it would hit it unless the block is this far away in x or in y.
TOWER_CLEAR_X, TOWER_CLEAR_Y = 0.07, 0.13


def _clear_of_tower(objects) -> bool:
    base = objects[0]
    return all(abs(o.xy[0] - base.xy[0]) >= TOWER_CLEAR_X or abs(o.xy[1] - base.xy[1]) >= TOWER_CLEAR_Y
               for o in objects[1:])


def _on(a: str, b: str) -> Subgoal:
    return Subgoal("on", a, b, f"stack the {a} on the {b}")


def sample_stack_script(variant: str, seed: int, robot: str = "panda") -> HiddenScript:
    """The hidden script of one ``stack_block`` episode (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n_blocks, n_distractors, kind = 2, 0, None
    if variant == "long_horizon":
        n_blocks = 3  # a tower of four (three subgoals) fell too often under the expert: 7-8 of 10 seeds
    elif variant == "ambiguous":
        kind = str(rng.choice(["which", "where"]))
        n_blocks = 3
    elif variant == "clutter":
        n_distractors = int(rng.integers(2, 5))
    elif variant != "basic":
        raise ValueError(f"unknown variant {variant!r}")
    colours = distinct_colours(rng, "block", n_blocks)
    blocks = [object_name(c, "block") for c in colours]
    entries = [("block", c, "item") for c in colours]
    entries += [(c, col, "distractor") for c, col in sample_distractors(rng, n_distractors, ("block",), set(blocks))]
    objects = build_objects(rng, entries)
    if variant == "long_horizon":  # keep the blocks still to stack out of the hand's way around the tower
        for _ in range(500):
            if _clear_of_tower(objects):
                break
            objects = build_objects(rng, entries)
        else:
            raise RuntimeError(f"stack_block seed {seed}: no layout keeps the blocks clear of the tower")

    facts: dict[str, str] = {}
    ambiguity = None
    if variant == "long_horizon":
        subgoals = [_on(blocks[i + 1], blocks[i]) for i in range(n_blocks - 1)]
        instruction = "stack " + ", then ".join(f"the {s.object} on the {s.target}" for s in subgoals)
        facts["order"] = "first " + ", then ".join(f"the {s.object} on the {s.target}" for s in subgoals)
        goal = instruction
    elif kind == "which":
        base, others = blocks[0], blocks[1:]
        item = others[int(rng.integers(len(others)))]
        subgoals = [_on(item, base)]
        instruction = f"stack a block on the {base}"
        facts["which_object"] = f"the {item}"
        question = f"Which block should I stack on the {base}: the {join_names(others)}?"
        ambiguity = Ambiguity("which", 0, "start", others, item, question, f"the {item}")
        goal = subgoals[0].text
    elif kind == "where":
        item, bases = blocks[0], blocks[1:]
        base = bases[int(rng.integers(len(bases)))]
        subgoals = [_on(item, base)]
        instruction = f"stack the {item} on another block"
        facts["where"] = f"on the {base}"
        question = f"Where should I put the {item}: on the {join_names(bases).replace(' or ', ' or on the ')}?"
        ambiguity = Ambiguity("where", 0, "place", bases, base, question, f"on the {base}")
        goal = subgoals[0].text
    else:
        subgoals = [_on(blocks[0], blocks[1])]
        instruction = subgoals[0].text
        goal = instruction
    scene = f"a table with {', '.join(o.name for o in objects)}"
    max_steps = STEPS_PER_SUBGOAL * len(subgoals) + (ASK_STEPS if ambiguity else 0)
    return HiddenScript(task=TASK, variant=variant, seed=seed, robot=robot, scene=scene, objects=objects, goal=goal,
                        instruction=instruction, subgoals=subgoals, facts=facts, ambiguity=ambiguity,
                        max_steps=max_steps)


class StackBlockEnv(PandaPlaceEnv):
    task_name = TASK

    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        return sample_stack_script(variant, seed, robot=cls.robot_uid)


ENV = StackBlockEnv
EXPERT = PickPlaceExpert
