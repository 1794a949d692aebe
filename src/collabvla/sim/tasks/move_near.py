"""Collab-Sim family ``move_near`` (Fetch; paper Table 2, "Move Near").

Move an item next to another one (within 10 cm, released). Variants:

* basic: two items of different categories: "move the red can near the blue sponge".
* long_horizon: two or three items moved in turn next to one anchor item:
  "move the red can near the blue sponge, then move the green apple near the blue sponge".
* ambiguous, kind "which" (start): two items of the moved category in different colours, the instruction names
  the category only ("move the can near the blue sponge"); kind "where" (after the grasp): two anchors of one
  category, the instruction names that category only ("move the red can near the sponge").
* clutter: basic plus two or three distractors.

Expert: ``collabvla.sim.experts_fetch.FetchPickPlaceExpert`` (puts the item beside the anchor on its freest side).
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
MIN_START_DISTANCE = 0.11  # items start farther than this from their anchor (the "near" check is < 0.10)


def _two_categories(rng: np.random.Generator) -> tuple[str, str]:
    i, j = rng.choice(len(FETCH_ITEMS), size=2, replace=False)
    return FETCH_ITEMS[int(i)], FETCH_ITEMS[int(j)]


def sample_move_near_script(variant: str, seed: int) -> HiddenScript:
    """The hidden script of one ``move_near`` episode (see the module docstring)."""
    rng = np.random.default_rng(seed)
    facts: dict[str, str] = {}
    ambiguity = None
    item_cat, anchor_cat = _two_categories(rng)
    n_items, n_anchors, n_distractors, kind = 1, 1, 0, None
    if variant == "long_horizon":
        n_items = int(rng.choice([2, 3]))
    elif variant == "ambiguous":
        kind = str(rng.choice(["which", "where"]))
        n_items, n_anchors = (2, 1) if kind == "which" else (1, 2)
    elif variant == "clutter":
        n_distractors = int(rng.integers(2, 4))
    elif variant != "basic":
        raise ValueError(f"unknown variant {variant!r}")

    if variant == "long_horizon":  # items of different categories, none the anchor's
        others = [c for c in FETCH_ITEMS if c != anchor_cat]
        cats = [others[int(i)] for i in rng.choice(len(others), size=n_items, replace=False)]
        item_entries = [(c, distinct_colours(rng, c, 1)[0], "item") for c in cats]
    else:
        item_entries = [(item_cat, c, "item") for c in distinct_colours(rng, item_cat, n_items)]
    anchor_entries = [(anchor_cat, c, "receptacle") for c in distinct_colours(rng, anchor_cat, n_anchors)]
    items = [object_name(col, c) for c, col, _ in item_entries]
    anchors = [object_name(col, c) for c, col, _ in anchor_entries]
    entries = anchor_entries + item_entries
    taken = set(items) | set(anchors)
    entries += [(c, col, "distractor") for c, col in
                pick_distractors(rng, n_distractors, tuple(x for x in FETCH_ITEMS if x not in (item_cat, anchor_cat))
                                 or FETCH_ITEMS, taken)]
    objects = _layout_apart(rng, entries, anchors, items)

    anchor = anchors[0]
    if variant == "long_horizon":
        subgoals = [Subgoal("near", it, anchor, f"move the {it} near the {anchor}") for it in items]
        instruction = ", then ".join(sg.text for sg in subgoals)
        facts["order"] = "first the " + ", then the ".join(items)
        goal = instruction
    elif kind == "which":
        true_item = items[int(rng.integers(n_items))]
        subgoals = [Subgoal("near", true_item, anchor, f"move the {true_item} near the {anchor}")]
        instruction = f"move the {item_cat} near the {anchor}"
        facts["which_object"] = f"the {true_item}"
        ambiguity = Ambiguity("which", 0, "start", items, true_item,
                              f"Which {item_cat} should I move: the {join_names(items)}?", f"the {true_item}")
        goal = subgoals[0].text
    elif kind == "where":
        anchor = anchors[int(rng.integers(n_anchors))]
        subgoals = [Subgoal("near", items[0], anchor, f"move the {items[0]} near the {anchor}")]
        instruction = f"move the {items[0]} near the {anchor_cat}"
        facts["where"] = f"near the {anchor}"
        ambiguity = Ambiguity("where", 0, "place", anchors, anchor,
                              f"Which {anchor_cat} should I put the {items[0]} near: the {join_names(anchors)}?",
                              f"near the {anchor}")
        goal = subgoals[0].text
    else:
        subgoals = [Subgoal("near", items[0], anchor, f"move the {items[0]} near the {anchor}")]
        instruction = goal = subgoals[0].text
    scene = f"a table with {', '.join(o.name for o in objects)}"
    return HiddenScript(task="move_near", variant=variant, seed=seed, robot=ROBOT, scene=scene, objects=objects,
                        goal=goal, instruction=instruction, subgoals=subgoals, facts=facts, ambiguity=ambiguity,
                        max_steps=STEPS_PER_SUBGOAL * len(subgoals) + (ASK_STEPS if ambiguity else 0))


def _layout_apart(rng: np.random.Generator, entries, anchors: list[str], items: list[str]):
    """A layout in which every item starts at least ``MIN_START_DISTANCE`` from every anchor."""
    for _ in range(2000):  # about one layout in ten qualifies for three items and one anchor
        objects = layout_objects(rng, entries)
        pos = {o.name: np.array(o.xy) for o in objects}
        if all(np.linalg.norm(pos[i] - pos[a]) >= MIN_START_DISTANCE for i in items for a in anchors):
            return objects
    raise RuntimeError(f"no layout keeps {items} {MIN_START_DISTANCE} m from {anchors}")


class MoveNearEnv(FetchTableEnv):
    task_name = "move_near"

    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        return sample_move_near_script(variant, seed)


ENV = MoveNearEnv
EXPERT = FetchPickPlaceExpert
