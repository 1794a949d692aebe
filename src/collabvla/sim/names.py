"""The names of Collab-Sim's task families and episode variants (pure Python, imports nothing heavy).

Table 2 order: the first four on Fetch, the last four on Panda standing in for WidowX.
"""

from __future__ import annotations

FETCH_TASKS: tuple[str, ...] = ("pick_item", "move_near", "open_close_drawer", "stack_item")
WIDOWX_TASKS: tuple[str, ...] = (
    "put_spoon_on_cloth",
    "put_carrot_on_plate",
    "stack_block",
    "put_eggplant_in_basket",
)
TASKS: tuple[str, ...] = FETCH_TASKS + WIDOWX_TASKS

# Variant proportions of the paper's suite (Sec. 4); "basic" is for training and debugging.
VARIANT_WEIGHTS: dict[str, float] = {"long_horizon": 0.5, "ambiguous": 0.3, "clutter": 0.2}
VARIANTS: tuple[str, ...] = ("basic", "long_horizon", "ambiguous", "clutter")

# Injected faults (``collabvla.sim.faults``): "drop" opens the gripper once while an item is carried (a real
# failure); "drop2" drops it on two successive carries of the same subgoal (a repeated failure: the expert
# notices, re-grasps, and the third attempt is fault-free).
FAULTS: tuple[str, ...] = ("drop", "drop2")
# What a collection can give the scripted expert: the injected faults, and "miss", a fault of its own plan: the
# first grasp of one subgoal closes beside the item; the expert notices the empty hand as it lifts, opens and
# grasps again, so the episode is a recovery to imitate (its missed attempt left out; ``collabvla.sim.faults``).
EXPERT_FAULTS: tuple[str, ...] = (*FAULTS, "miss")
# The families whose expert notices a dropped item and re-grasps it (the Panda pick-and-place expert); the Fetch
# experts cannot re-plan a subgoal yet, so "drop2" is refused for them.
REPLANNING_TASKS: tuple[str, ...] = WIDOWX_TASKS
# The families whose expert notices an empty hand after a grasp and grasps again ("miss"): every pick-and-place
# family (the Panda expert, and the Fetch one on its lift); not the drawer, whose knob is no item.
MISS_TASKS: tuple[str, ...] = tuple(t for t in TASKS if t != "open_close_drawer")
