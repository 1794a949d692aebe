"""Shared by the Panda ("WidowX" stand-in) families that put items on or in a receptacle.

``put_spoon_on_cloth``, ``put_carrot_on_plate`` and ``put_eggplant_in_basket`` differ only in their item,
receptacle and relation; :func:`sample_place_script` draws their hidden scripts per variant:

* basic: one item, one receptacle: "put the red spoon on the blue cloth".
* long_horizon: two or three items of the item category, one receptacle, placed in the given order on slots
  side by side: "put the red spoon, then the green spoon on the blue cloth".
* ambiguous, kind "which" (start): two or three items of the same category, the instruction names only the
  category; kind "where" (after the grasp): two receptacles, the instruction names only their category.
* clutter: basic plus two to four distractors of other graspable categories.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collabvla.sim.catalogue import CATEGORIES, SceneObject, object_name
from collabvla.sim.env import CollabSimEnv
from collabvla.sim.layout import distinct_colours, join_names, sample_poses
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal

GRASPABLE_DISTRACTORS = ("spoon", "carrot", "eggplant", "block", "ball")
STEPS_PER_SUBGOAL = 70
ASK_STEPS = 10


@dataclass(frozen=True)
class PlaceFamily:
    """A put-item-on/in-receptacle family: its task name, item and receptacle categories and relation."""

    task: str
    item: str
    receptacle: str
    relation: str  # "on" or "in"

    @property
    def prep(self) -> str:
        return "in" if self.relation == "in" else "on"


def slots(n: int, pitch: float) -> list[tuple[float, float]]:
    """``n`` places side by side along y on a receptacle, ``pitch`` apart, centred."""
    return [(0.0, (i - (n - 1) / 2) * pitch) for i in range(n)]


def slot_pitch(fam: PlaceFamily) -> float:
    """Distance between side-by-side slots: an item's width plus room for the opening fingers (2 cm), or, for a
    basket the items are dropped into, the item's width plus 4 mm."""
    width = 2 * CATEGORIES[fam.item].half_extents[1]
    return width + 0.004 if fam.relation == "in" else width + 0.02


def sample_distractors(rng, k: int, exclude_categories: tuple[str, ...], taken: set[str]) -> list[tuple[str, str]]:
    """``k`` (category, colour) distractors of graspable categories outside ``exclude_categories``."""
    cats = [c for c in GRASPABLE_DISTRACTORS if c not in exclude_categories]
    out: list[tuple[str, str]] = []
    while len(out) < k:
        cat = cats[int(rng.integers(len(cats)))]
        colours = CATEGORIES[cat].colours
        colour = colours[int(rng.integers(len(colours)))]
        if object_name(colour, cat) not in taken:
            taken.add(object_name(colour, cat))
            out.append((cat, colour))
    return out


def build_objects(rng, entries: list[tuple[str, str, str]]) -> list[SceneObject]:
    """SceneObjects for (category, colour, role) entries, laid out without overlaps."""
    poses = sample_poses(rng, [c for c, _, _ in entries])
    return [SceneObject(object_name(colour, cat), cat, colour, (x, y), yaw, role)
            for (cat, colour, role), (x, y, yaw) in zip(entries, poses, strict=True)]


def sample_place_script(fam: PlaceFamily, variant: str, seed: int, robot: str = "panda") -> HiddenScript:
    """The hidden script of one episode of a put-on/in family (see the module docstring)."""
    rng = np.random.default_rng(seed)
    item, rec, prep = fam.item, fam.receptacle, fam.prep
    n_items, n_recs, n_distractors = 1, 1, 0
    kind = None
    if variant == "long_horizon":
        n_items = int(rng.choice([2, 3]))
    elif variant == "ambiguous":
        kind = str(rng.choice(["which", "where"]))
        if kind == "which":
            n_items = int(rng.choice([2, 3]))
        else:
            n_recs = 2
    elif variant == "clutter":
        n_distractors = int(rng.integers(2, 5))
    elif variant != "basic":
        raise ValueError(f"unknown variant {variant!r}")

    item_colours = distinct_colours(rng, item, n_items)
    rec_colours = distinct_colours(rng, rec, n_recs)
    items = [object_name(c, item) for c in item_colours]
    recs = [object_name(c, rec) for c in rec_colours]
    entries = [(rec, c, "receptacle") for c in rec_colours] + [(item, c, "item") for c in item_colours]
    taken = set(items) | set(recs)
    entries += [(c, col, "distractor") for c, col in sample_distractors(rng, n_distractors, (item, rec), taken)]
    objects = build_objects(rng, entries)

    facts: dict[str, str] = {}
    ambiguity = None
    target = recs[0]
    if variant == "long_horizon":
        pitch = slot_pitch(fam)
        subgoals = [Subgoal(fam.relation, it, target, f"put the {it} {prep} the {target}", slot=s)
                    for it, s in zip(items, slots(n_items, pitch), strict=True)]
        seq = ", then the ".join(items)
        instruction = f"put the {seq} {prep} the {target}"
        facts["order"] = "first the " + ", then the ".join(items)
        goal = instruction
    elif kind == "which":
        true_item = items[int(rng.integers(n_items))]
        subgoals = [Subgoal(fam.relation, true_item, target, f"put the {true_item} {prep} the {target}")]
        instruction = f"put the {item} {prep} the {target}"
        facts["which_object"] = f"the {true_item}"
        question = f"Which {item} should I pick up: the {join_names(items)}?"
        ambiguity = Ambiguity("which", 0, "start", items, true_item, question, f"the {true_item}")
        goal = subgoals[0].text
    elif kind == "where":
        target = recs[int(rng.integers(n_recs))]
        subgoals = [Subgoal(fam.relation, items[0], target, f"put the {items[0]} {prep} the {target}")]
        instruction = f"put the {items[0]} {prep} the {rec}"
        facts["where"] = f"{prep} the {target}"
        question = f"Which {rec} should I put the {items[0]} {prep}: the {join_names(recs)}?"
        ambiguity = Ambiguity("where", 0, "place", recs, target, question, f"{prep} the {target}")
        goal = subgoals[0].text
    else:
        subgoals = [Subgoal(fam.relation, items[0], target, f"put the {items[0]} {prep} the {target}")]
        instruction = subgoals[0].text
        goal = instruction
    scene = f"a table with {', '.join(o.name for o in objects)}"
    max_steps = STEPS_PER_SUBGOAL * len(subgoals) + (ASK_STEPS if ambiguity else 0)
    return HiddenScript(task=fam.task, variant=variant, seed=seed, robot=robot, scene=scene, objects=objects,
                        goal=goal, instruction=instruction, subgoals=subgoals, facts=facts, ambiguity=ambiguity,
                        max_steps=max_steps)


class PandaPlaceEnv(CollabSimEnv):
    """Base env of the Panda put-on/in families; a family sets ``family``."""

    robot_uid = "panda"
    family: PlaceFamily

    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        return sample_place_script(cls.family, variant, seed, robot=cls.robot_uid)
