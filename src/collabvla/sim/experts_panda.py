"""The Panda waypoint expert: pick an item from above, carry it, put it on or in a target (ee-delta control).

Used by all four Panda families. Per subgoal: (ask which item, in ambiguous "which" episodes) -> above the
item -> down -> close -> lift -> (ask where, in ambiguous "where" episodes) -> above the target's slot ->
down -> open -> up. Plan strings: "pick up the <item>" until the item is lifted, then the subgoal
"put the <item> on the <target>". The Panda's fingers close along world y, so items lie along x. An item that
falls from the hand (an injected "drop2" fault), or was never grasped (a "miss" fault: the first grasp of a
subgoal aims short of it), is picked up again from where it lies.
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.catalogue import CATEGORIES
from collabvla.sim.env import quat_to_matrix
from collabvla.sim.experts import GRIPPER_CLOSED, Ask, Hold, ItemDropped, Move, ScriptedExpert

CARRY_Z = 0.14  # carrying height of the tool centre point (m above the table)
ABOVE = 0.07  # approach height above a grasp or place point
MIN_GRASP_Z = 0.008  # never drive the fingertips into the table
RELEASE_CLEARANCE = 0.012  # on release the fingers open to the item's width plus this, not fully (neighbours)
APPROACH_CLEARANCE = 0.026  # on approach the fingers open to the item's width plus this (room for small errors)
MAX_SPEED = 0.03  # top tool-centre-point speed, metres per control step (ScriptedExpert.max_speed)
REGRASP_WAIT = 4  # still steps, fingers open, after noticing a drop: the item comes to rest before the re-grasp
MAX_ATTEMPTS = 4  # grasps per subgoal before the expert gives up (the injected "drop2" takes two)


def opening_command(opening: float) -> float:
    """The gripper action that opens the Panda's fingers ``opening`` metres apart in total.

    The gripper controller maps [-1, 1] to a finger position of [-0.01, 0.04] m each.
    """
    return float(min(1.0, 2 * (opening / 2 + 0.01) / 0.05 - 1))


class PickPlaceExpert(ScriptedExpert):
    """Solves every subgoal of a put-on/in or stack script by pick and place (see the module docstring).

    With ``watch_drops`` (``run_expert(..., fault="drop2")``) it re-plans a subgoal whose item fell from the
    hand: it opens the fingers, waits ``REGRASP_WAIT`` steps for the item to come to rest, and picks it up again
    from where it lies (at most ``MAX_ATTEMPTS`` attempts per subgoal, then it gives the episode up)."""

    max_speed = MAX_SPEED
    replans_drops = True
    recovers_misses = True

    def grasp_point(self, name: str) -> np.ndarray:
        p = self.env.object_position(name)
        return np.array([p[0], p[1], max(p[2], MIN_GRASP_Z)])

    def place_point(self, item: str, target: str, relation: str, slot: tuple[float, float]) -> np.ndarray:
        """Where the tool centre point releases ``item``: over ``target``'s slot, just above where it rests."""
        env = self.env
        tp = env.object_position(target)
        offset = quat_to_matrix(env.object_quat(target)) @ np.array([slot[0], slot[1], 0.0])
        item_hz = env.half_extents(item)[2]
        spec = CATEGORIES[env.hidden_script.object(target).category]
        if relation == "in" and spec.shape == "basket":  # drop in from just above the rim (items may pile)
            z = env.object_top_z(target) + item_hz + 0.015
        else:
            z = env.object_top_z(target) + item_hz + 0.012
        return np.array([tp[0] + offset[0], tp[1] + offset[1], z])

    def carry_z(self, item: str) -> float:
        """Carrying height: CARRY_Z, or higher so the item clears the tallest other object (e.g. a tower)."""
        env = self.env
        tops = [env.object_top_z(o.name) for o in self.script.objects if o.name != item]
        return max([CARRY_Z] + [t + 2 * env.half_extents(item)[2] + 0.03 for t in tops])

    def item_width(self, item: str) -> float:
        """The item's extent across the fingers (world y, items lie along x)."""
        return 2 * float(self.env.half_extents(item)[1])

    def in_hand_offset(self, item: str) -> np.ndarray:
        """Where the grasped item sits relative to the tool centre point, in xy (the grasp is never exact)."""
        d = self.env.object_position(item) - self.env.tcp_position()
        return np.array([d[0], d[1], 0.0]) if np.linalg.norm(d[:2]) < 0.03 else np.zeros(3)

    def pick(self, item: str, index: int):
        plan = f"pick up the {item}"
        miss = self.miss_offset(index, item)  # zeros but for a "miss" fault's grasp, which aims short of the item
        g = self.grasp_point(item) + miss
        # fingers opened just wider than the item, so they do not catch a neighbour (e.g. a basket wall)
        opened = opening_command(self.item_width(item) + APPROACH_CLEARANCE)
        yield Move(g + [0, 0, ABOVE], opened, plan, index, tol=0.015, max_steps=25)
        yield Move(self.grasp_point(item) + miss, opened, plan, index, tol=0.006, max_steps=15, noisy=False)
        yield Hold(GRIPPER_CLOSED, 4, plan, index)
        yield Move(self.grasp_point(item) * [1, 1, 0] + [0, 0, self.carry_z(item)], GRIPPER_CLOSED, plan, index,
                   tol=0.02, max_steps=15, carrying=item)

    def place(self, item: str, target: str, relation: str, slot, index: int):
        prep = "in" if relation == "in" else "on"
        plan = f"put the {item} {prep} the {target}"
        p = self.place_point(item, target, relation, slot) - self.in_hand_offset(item)
        yield Move(np.array([p[0], p[1], max(self.carry_z(item), p[2] + ABOVE)]), GRIPPER_CLOSED, plan, index,
                   tol=0.015, max_steps=25, carrying=item)
        # aim again from close by: the item, not the tool centre point, must end up over the slot
        p = self.place_point(item, target, relation, slot) - self.in_hand_offset(item)
        yield Move(p, GRIPPER_CLOSED, plan, index, tol=0.005, max_steps=15, noisy=False, carrying=item)
        release = opening_command(self.item_width(item) + RELEASE_CLEARANCE)
        yield Hold(release, 3, plan, index)
        yield Move(p + [0, 0, ABOVE], release, plan, index, tol=0.02, max_steps=10)

    def solve(self):
        amb = self.script.ambiguity
        for i, sg in enumerate(self.script.subgoals):
            item, target = sg.object, sg.target
            if amb is not None and amb.subgoal_index == i and amb.phase == "start":
                category = self.script.object(amb.candidates[0]).category
                answer = yield Ask(amb.question, f"ask which {category} to pick up", i)
                item = self.resolve_answer(answer, amb.candidates)
            ask_where = amb is not None and amb.subgoal_index == i and amb.phase == "place"
            for attempt in range(MAX_ATTEMPTS):
                try:
                    yield from self.pick(item, i)
                    if ask_where:  # asked once: a re-grasp goes to the target already named
                        category = self.script.object(amb.candidates[0]).category
                        answer = yield Ask(amb.question, f"ask which {category} to put the {item} on", i)
                        target, ask_where = self.resolve_answer(answer, amb.candidates), False
                    yield from self.place(item, target, sg.relation, sg.slot, i)
                    break
                except ItemDropped:  # noticed from simulator state (watch_drops): open, let it settle, re-grasp
                    if attempt == MAX_ATTEMPTS - 1:
                        return
                    opened = opening_command(self.item_width(item) + APPROACH_CLEARANCE)
                    yield Hold(opened, REGRASP_WAIT, f"pick up the {item}", i)
