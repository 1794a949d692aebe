"""Waypoint experts of the Fetch families (ee-delta control with the gripper pointing down).

Fetch's action has Panda's layout (``collabvla.sim.fetch``), so these experts use the generic
:class:`~collabvla.sim.experts.ScriptedExpert` driver and only decide waypoints:

* :class:`FetchPickPlaceExpert` (``pick_item``, ``move_near``, ``stack_item``): per subgoal, (ask which item,
  ambiguous "which" episodes) -> above the item -> down -> close -> lift -> (ask where, ambiguous "where"
  episodes) -> then by relation: ``lifted`` holds the item up (or, when a later subgoal follows, puts it back
  where it was), ``near`` sets it down beside the target on the freest side, ``on`` sets it on the target's top.
  The fingers go down opened as wide as the neighbours allow (``grasp_opening``): a finger coming down 6 mm
  beside a tower knocked it over.
* :class:`FetchDrawerExpert` (``open_close_drawer``): (ask which drawer) -> above the knob's outer half ->
  down (without noise) -> close on the knob -> pull it out along -x (open) or push it in along +x (close)
  -> let go -> up.

Action noise: ``run_expert`` executes the expert's action plus Gaussian noise on the motion dimensions. Fetch's
stiff ee-position controller follows each noisy step almost fully, so at the base's 1 cm the release point of
a stack is off by ~1.6 cm (more than the 1.5 cm a block on a block allows); these experts scale the noise by
``FETCH_NOISE_SCALE`` (``noise_mask``), so demos still show corrections.

Plan strings: "pick up the <item>" until the item is lifted, then the subgoal's own text; ask steps
"ask which <category> ..." as in the Panda experts. Fetch's fingers close along world y, so items lie along x.
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.catalogue import CATEGORIES
from collabvla.sim.experts import GRIPPER_CLOSED, Ask, Hold, ItemDropped, Move, ScriptedExpert
from collabvla.sim.fetch import CARRY_HEIGHT, FETCH_REGION

# Fetch's fingers open to 2 x 5 cm at +1, wider than the gaps between items: the expert opens to 2 x 3.5 cm.
GRIPPER_OPEN = 0.5
FINGER_RANGE = (-0.01, 0.05)  # each finger's offset from the centre (m) at gripper -1 and +1 (fetch.py)
FINGER_THICKNESS = 0.012  # a finger's width along y, outward of its pad (a 6 mm gap still touched, fetch_experts_slow)
FINGER_MARGIN = 0.005  # kept between a finger's outer face and a neighbour when the opening is narrowed
GRASP_MARGIN = 0.008  # the narrowest opening still leaves this between each pad and the item
ABOVE = 0.08  # approach height above a grasp or place point (m)
FINGER_REACH = 0.031  # the fingertips reach this far below the tool centre point (Fetch's finger mesh)
MIN_GRASP_Z = 0.038  # so the tool centre point never goes lower than this (fingertips just above the table)
NEAR_OFFSET = 0.08  # centre distance at which "near" puts an item beside its target (the check is < 0.10)
PLACE_CLEARANCE = 0.012  # release height of an item's bottom above the surface it goes on
# A sphere (the apple) is released almost touching: PhysX has no rolling friction, so any speed it picks up
# falling 1.2 cm off the opening fingers keeps it rolling (away from where "near" put it).
ROUND_PLACE_CLEARANCE = 0.002
APPROACH_CLEARANCE = 0.03  # the open fingertips pass this far over the top of the item they go down to
FETCH_NOISE_SCALE = 0.5  # of run_expert's action noise, on the motion dimensions (module docstring)
FETCH_MAX_SPEED = 0.03  # top tool-centre-point speed of every Fetch expert, metres per control step
REGRASP_WAIT = 4  # still steps, fingers open, after noticing an empty hand (a "miss" fault), as the Panda expert's
MAX_ATTEMPTS = 3  # grasps per subgoal before the expert gives up


class FetchPickPlaceExpert(ScriptedExpert):
    """Solves ``lifted``, ``near`` and ``on`` subgoals by top-down pick and place (module docstring)."""

    noise_mask = (FETCH_NOISE_SCALE, FETCH_NOISE_SCALE, FETCH_NOISE_SCALE, 0.0)
    # Top speed, metres per control step, as the Panda experts and the drawer: uncapped, a pick_item demo was
    # 12 steps, its reach to the item one or two saturated steps (docs/sim.md, "Expert speed").
    max_speed = FETCH_MAX_SPEED
    # an empty hand after the grasp (a "miss" fault) is noticed on the lift and grasped again; a drop while
    # carrying is not (its carries are not watched), so "drop2" stays refused
    recovers_misses = True

    def grasp_point(self, name: str) -> np.ndarray:
        p = self.env.object_position(name)
        return np.array([p[0], p[1], max(p[2], MIN_GRASP_Z)])

    def carry_z(self, item: str) -> float:
        """Carrying height of the tool centre point: above everything standing on the table."""
        tops = [self.env.object_top_z(n) for n in self.env.actors if n != item]
        need = max(tops, default=0.0) + 2 * self.env.half_extents(item)[2] + 0.04
        return max(CARRY_HEIGHT, need)

    def clear_z(self, item: str) -> float:
        """Lowest travel height of the tool centre point that keeps the fingertips over every other object."""
        tops = [self.env.object_top_z(n) for n in self.env.actors if n != item]
        return max(tops, default=0.0) + FINGER_REACH + 0.02

    def grasp_opening(self, item: str) -> float:
        """The gripper command to go down to ``item`` with: ``GRIPPER_OPEN``, or narrower where a neighbour stands
        within the open fingers' reach along y (a finger coming down beside a tower knocks it over), but never
        narrower than the item's own half-width plus ``GRASP_MARGIN``."""
        env = self.env
        p, half = env.object_position(item), env.half_extents(item)
        lo, hi = FINGER_RANGE
        widest = lo + (GRIPPER_OPEN + 1) / 2 * (hi - lo)  # each finger's offset at GRIPPER_OPEN
        reach = widest
        for name in env.actors:
            if name == item:
                continue
            q, r = env.object_position(name), float(max(env.half_extents(name)[:2]))
            if abs(q[0] - p[0]) >= r + half[0] + FINGER_THICKNESS:  # not beside the fingers along x
                continue
            reach = min(reach, abs(q[1] - p[1]) - r - FINGER_THICKNESS - FINGER_MARGIN)
        offset = float(np.clip(reach, min(half[1] + GRASP_MARGIN, widest), widest))
        return float(2 * (offset - lo) / (hi - lo) - 1)

    def pick(self, item: str, index: int):
        plan = f"pick up the {item}"
        miss = self.miss_offset(index, item)  # zeros but for a "miss" fault's grasp, which aims short of the item
        g = self.grasp_point(item) + miss
        opening = self.grasp_opening(item)
        # approach from above at a height that clears the other objects (a tower, say) and the item itself (a
        # can is 8 cm tall: sweeping in 1 cm over its top, a noisy step tips it over), then go straight down
        own = self.env.object_top_z(item) + FINGER_REACH + APPROACH_CLEARANCE
        yield Move(np.array([g[0], g[1], max(g[2] + ABOVE, own, self.clear_z(item))]), opening, plan, index,
                   tol=0.012, max_steps=30)
        yield Move(self.grasp_point(item) + miss, opening, plan, index, tol=0.008, max_steps=15)
        yield Hold(GRIPPER_CLOSED, 4, plan, index)
        g = self.grasp_point(item) + miss
        yield Move(np.array([g[0], g[1], self.carry_z(item)]), GRIPPER_CLOSED, plan, index, tol=0.02,
                   max_steps=15, carrying=item)

    def pick_until_held(self, item: str, index: int):
        """``pick``, again after an empty hand is noticed on the lift (``watch_drops``: a "miss" fault): open where
        the hand is, wait, rise straight up (not to sweep the item over) and grasp again; at most
        ``MAX_ATTEMPTS`` grasps, then the expert gives the episode up (returns False)."""
        for attempt in range(MAX_ATTEMPTS):
            try:
                yield from self.pick(item, index)
                return True
            except ItemDropped:
                if attempt == MAX_ATTEMPTS - 1:
                    return False
                opening, plan = self.grasp_opening(item), f"pick up the {item}"
                yield Hold(opening, REGRASP_WAIT, plan, index)
                up = self.env.tcp_position() * [1, 1, 0] + [0, 0, self.clear_z(item) + ABOVE / 2]
                yield Move(up, opening, plan, index, tol=0.015, max_steps=10)
        return False

    def set_down(self, item: str, xy, surface_z: float, plan: str, index: int):
        """Carry ``item`` over ``xy``, lower it until its bottom is just above ``surface_z``, let go, go up."""
        env = self.env
        # where the item sits in the hand: the tool centre point's offset from the item's centre (the fingers
        # centre it across y, not along x), so that the item, not the hand, ends up over ``xy``
        offset = env.tcp_position() - env.object_position(item)
        x, y = xy[0] + offset[0], xy[1] + offset[1]
        round_item = CATEGORIES[env.hidden_script.object(item).category].shape == "sphere"
        clearance = ROUND_PLACE_CLEARANCE if round_item else PLACE_CLEARANCE
        z = surface_z + env.half_extents(item)[2] + clearance + offset[2]
        carry = max(self.carry_z(item), z)
        yield Move(np.array([x, y, carry]), GRIPPER_CLOSED, plan, index, tol=0.015, max_steps=30)
        yield Move(np.array([x, y, z]), GRIPPER_CLOSED, plan, index, tol=0.01, max_steps=15)
        yield Hold(GRIPPER_CLOSED, 2, plan, index)  # settle over the spot before letting go
        yield Hold(GRIPPER_OPEN, 3, plan, index)
        yield Move(np.array([x, y, z + ABOVE]), GRIPPER_OPEN, plan, index, tol=0.02, max_steps=10)

    def near_point(self, item: str, target: str) -> np.ndarray:
        """A spot ``NEAR_OFFSET`` from ``target`` in the workspace, preferably along x (the fingers open along y),
        as far as possible from every other object."""
        env = self.env
        t = env.object_position(target)[:2]
        others = [env.object_position(n)[:2] for n in env.actors if n not in (item, target)]
        x0, x1, y0, y1 = FETCH_REGION
        best, best_score = None, -np.inf
        for angle in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            p = t + NEAR_OFFSET * np.array([np.cos(angle), np.sin(angle)])
            outside = max(x0 - 0.03 - p[0], p[0] - x1 - 0.03, y0 - 0.03 - p[1], p[1] - y1 - 0.03, 0.0)
            clear = min((float(np.linalg.norm(p - o)) for o in others), default=1.0)
            # the fingers open along y: beside the target along y, letting go would push the target away
            score = min(clear, 0.2) - 10 * outside - 0.05 * abs(np.sin(angle))
            if score > best_score:
                best, best_score = p, score
        return np.asarray(best)

    def solve(self):
        amb = self.script.ambiguity
        subgoals = self.script.subgoals
        for i, sg in enumerate(subgoals):
            item, target = sg.object, sg.target
            if amb is not None and amb.subgoal_index == i and amb.phase == "start":
                category = self.script.object(amb.candidates[0]).category
                answer = yield Ask(amb.question, f"ask which {category} to pick up", i)
                item = self.resolve_answer(answer, amb.candidates)
            start_xy = self.env.object_position(item)[:2].copy()
            if not (yield from self.pick_until_held(item, i)):
                return
            if amb is not None and amb.subgoal_index == i and amb.phase == "place":
                category = self.script.object(amb.candidates[0]).category
                answer = yield Ask(amb.question, f"ask which {category} to put the {item} {_prep(sg.relation)}", i)
                target = self.resolve_answer(answer, amb.candidates)
            if sg.relation == "lifted":
                if i < len(subgoals) - 1:  # a later subgoal follows: put the item back where it was
                    yield Hold(GRIPPER_CLOSED, 2, sg.text, i)
                    yield from self.set_down(item, start_xy, 0.0, f"put down the {item}", i)
                else:
                    yield Hold(GRIPPER_CLOSED, 3, sg.text, i)
            elif sg.relation == "near":
                yield from self.set_down(item, self.near_point(item, target), 0.0, sg.text, i)
            elif sg.relation == "on":
                t = self.env.object_position(target)
                yield from self.set_down(item, t[:2], self.env.object_top_z(target), sg.text, i)
            else:
                raise ValueError(f"FetchPickPlaceExpert cannot solve relation {sg.relation!r}")


def _prep(relation: str) -> str:
    return {"on": "on", "near": "near", "in": "in"}.get(relation, "to")


class FetchDrawerExpert(ScriptedExpert):
    """Opens or closes drawers by their knob: pinch it from above, pull it out (-x) or push it in (+x)."""

    noise_mask = (FETCH_NOISE_SCALE, FETCH_NOISE_SCALE, FETCH_NOISE_SCALE, 0.0)
    # Top speed, metres per control step: uncapped, the reach to the knob was one or two saturated steps, too few
    # frames for a policy to learn the approach from (docs/sim.md, "Expert speed").
    max_speed = FETCH_MAX_SPEED

    pull_margin = 0.01  # go this much past the target opening (the joint's limits stop the drawer)
    # Pinch the knob this far above its centre: the palm (3 cm above the tool centre point, 8 cm deep along x)
    # then clears the cabinet's top while the fingers (down to 3 cm below it) still hold the knob.
    knob_grip_height = 0.015
    # ... and this far out from its centre (towards -x, its free end; the knob sticks out 5 cm): pinched at the
    # centre, a noisy approach 1 cm towards the cabinet set a fingertip on the cabinet's front edge, and the
    # hand, pressing down on it, stuck there (3 of 10 long-horizon episodes failed so)
    knob_grip_out = 0.01

    def solve(self):
        env = self.env
        amb = self.script.ambiguity
        for i, sg in enumerate(self.script.subgoals):
            name = sg.object
            verb = "open" if sg.relation == "open" else "close"
            if amb is not None and amb.subgoal_index == i and amb.phase == "start":
                answer = yield Ask(amb.question, f"ask which drawer to {verb}", i)
                name = self.resolve_answer(answer, amb.candidates)
            plan = f"{verb} the {name}"
            grip = np.array([-self.knob_grip_out, 0.0, self.knob_grip_height])
            yield Move(env.knob_position(name) + grip + [0, 0, ABOVE], GRIPPER_OPEN, plan, i, tol=0.012, max_steps=30)
            yield Move(env.knob_position(name) + grip, GRIPPER_OPEN, plan, i, tol=0.006, max_steps=15, noisy=False)
            yield Hold(GRIPPER_CLOSED, 4, plan, i)
            travel = env.drawer_travel(name)
            now = env.drawer_opening(name)
            goal = travel + self.pull_margin if sg.relation == "open" else -self.pull_margin
            # the drawer opens towards -x: the knob moves by -(goal - now) in x
            target = env.knob_position(name) + grip - np.array([goal - now, 0.0, 0.0])
            yield Move(target, GRIPPER_CLOSED, plan, i, tol=0.008, max_steps=25)
            yield Hold(GRIPPER_OPEN, 3, plan, i)
            yield Move(env.tcp_position() * [1, 1, 0] + [0, 0, env.knob_position(name)[2] + ABOVE], GRIPPER_OPEN,
                       plan, i, tol=0.02, max_steps=10)
