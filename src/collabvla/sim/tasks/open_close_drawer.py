"""Collab-Sim family ``open_close_drawer`` (Fetch; paper Table 2, "Open/Close Drawer").

A drawer is a cabinet (a static shell) with one drawer on a prismatic joint (``primitives.build_drawer``),
its front facing the robot (yaw = pi, so it opens towards -x) with a knob sticking out that Fetch's
downward fingers pinch. Each episode asks to open a closed drawer or to close an open one. Variants:

* basic: one drawer, open or closed at the start: "open the white drawer" / "close the white drawer".
* long_horizon: two drawers side by side; two or three chained toggles, the last one of each drawer must hold
  at the end: "open the white drawer, then close the blue drawer, then close the white drawer".
* ambiguous: two drawers in the same state; the instruction says "open the drawer" (or "close"), the expert
  asks which one at the start.
* clutter: one drawer with two or three distractor items on the table beside it and on its top.

Progress: ``open`` holds when the drawer is out by >= ``OPEN_FRACTION`` of its travel, ``closed`` when it is
within ``CLOSED_TOLERANCE`` of shut. Expert: ``collabvla.sim.experts_fetch.FetchDrawerExpert``.
"""

from __future__ import annotations

import numpy as np
import sapien

from collabvla.sim.catalogue import Category, SceneObject, object_name, register_category
from collabvla.sim.env import _np
from collabvla.sim.experts_fetch import FetchDrawerExpert
from collabvla.sim.fetch import FETCH_ITEMS, ROBOT, FetchTableEnv, pick_distractors
from collabvla.sim.layout import distinct_colours, join_names
from collabvla.sim.primitives import DrawerSpec, yaw_quat
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal

DRAWER = register_category(Category("drawer", "drawer", (0.08, 0.07, 0.04), ("white", "blue", "yellow", "green"),
                                    graspable=False))
TRAVEL = 0.10
KNOB = (0.025, 0.008, 0.008)  # half sizes of the knob: 5 cm out from the drawer front, 1.6 cm across
OPEN_FRACTION = 0.75
CLOSED_TOLERANCE = 0.02
# Where the closed knob sits (x) is fixed by reach: closed at x = -0.34, fully open at -0.44 (docs/sim.md).
KNOB_CLOSED_X = -0.34
DRAWER_SIDE_Y = 0.085  # two drawers stand at y = +-this
STEPS_PER_SUBGOAL = 45
ASK_STEPS = 10


def drawer_spec(colour: str) -> DrawerSpec:
    """The Fetch drawer: outer sizes from the category, a knob that sticks out, the front in the cabinet colour."""
    return DrawerSpec(outer=DRAWER.dims, travel=TRAVEL, handle=KNOB, cabinet_colour=colour, drawer_colour=colour,
                      handle_colour="grey")


def knob_local_x(spec: DrawerSpec) -> float:
    """The knob centre's distance from the cabinet centre along the opening direction, drawer closed."""
    return spec.wall / 2 + (spec.outer[0] - spec.wall) + spec.handle[0]


def cabinet_x() -> float:
    """Cabinet centre x so that the closed knob sits at ``KNOB_CLOSED_X`` (the cabinet faces -x)."""
    return KNOB_CLOSED_X + knob_local_x(drawer_spec("white"))


def _drawer(colour: str, y: float, start_open: float) -> SceneObject:
    """A drawer object; ``extra["drawer"]`` carries the Fetch spec to ``primitives.build_scene_object``."""
    spec = drawer_spec(colour)
    geometry = {"travel": spec.travel, "handle": list(spec.handle), "drawer_colour": spec.drawer_colour,
                "handle_colour": spec.handle_colour}
    return SceneObject(object_name(colour, "drawer"), "drawer", colour, (cabinet_x(), y), float(np.pi), "item",
                       extra={"start_open": float(start_open), "drawer": geometry})


def _opening(rng: np.random.Generator) -> float:
    """How far an open drawer starts out (m): most of its travel."""
    return float(rng.uniform(0.8, 1.0) * TRAVEL)


def sample_drawer_script(variant: str, seed: int) -> HiddenScript:
    """The hidden script of one ``open_close_drawer`` episode (see the module docstring)."""
    rng = np.random.default_rng(seed)
    facts: dict[str, str] = {}
    ambiguity = None
    distractors: list[SceneObject] = []
    if variant in ("basic", "clutter"):
        colour = distinct_colours(rng, "drawer", 1)[0]
        start_open = bool(rng.integers(2))
        drawers = [_drawer(colour, float(rng.uniform(-0.03, 0.03)), _opening(rng) if start_open else 0.0)]
        name = drawers[0].name
        sg = Subgoal("closed" if start_open else "open", name, None,
                     f"{'close' if start_open else 'open'} the {name}")
        subgoals = [sg]
        instruction = goal = sg.text
        if variant == "clutter":
            distractors = _clutter(rng, drawers[0], int(rng.integers(2, 4)))
    elif variant in ("long_horizon", "ambiguous"):
        colours = distinct_colours(rng, "drawer", 2)
        names = [object_name(c, "drawer") for c in colours]
        if variant == "long_horizon":
            state = {n: bool(rng.integers(2)) for n in names}  # True: open
            order = [names[int(i)] for i in rng.permutation(2)]
            if int(rng.choice([2, 3])) == 3:
                order.append(order[0])
            drawers = [_drawer(c, y, _opening(rng) if state[n] else 0.0)
                       for c, n, y in zip(colours, names, (-DRAWER_SIDE_Y, DRAWER_SIDE_Y), strict=True)]
            subgoals = []
            for k, n in enumerate(order):
                verb = "close" if state[n] else "open"
                state[n] = not state[n]
                last_for_drawer = n not in order[k + 1:]
                subgoals.append(Subgoal("open" if verb == "open" else "closed", n, None, f"{verb} the {n}",
                                        persistent=last_for_drawer))
            instruction = ", then ".join(sg.text for sg in subgoals)
            facts["order"] = "first the " + ", then the ".join(sg.object for sg in subgoals)
            goal = instruction
        else:
            start_open = bool(rng.integers(2))
            drawers = [_drawer(c, y, _opening(rng) if start_open else 0.0)
                       for c, y in zip(colours, (-DRAWER_SIDE_Y, DRAWER_SIDE_Y), strict=True)]
            true_name = names[int(rng.integers(2))]
            verb = "close" if start_open else "open"
            subgoals = [Subgoal("closed" if start_open else "open", true_name, None, f"{verb} the {true_name}")]
            instruction = f"{verb} the drawer"
            facts["which_object"] = f"the {true_name}"
            ambiguity = Ambiguity("which", 0, "start", names, true_name,
                                  f"Which drawer should I {verb}: the {join_names(names)}?", f"the {true_name}")
            goal = subgoals[0].text
    else:
        raise ValueError(f"unknown variant {variant!r}")
    objects = drawers + distractors
    states = ", ".join(f"{d.name} {'open' if d.extra['start_open'] > 0 else 'closed'}" for d in drawers)
    scene = f"a table with {states}" + (f"; also {', '.join(o.name for o in distractors)}" if distractors else "")
    return HiddenScript(task="open_close_drawer", variant=variant, seed=seed, robot=ROBOT, scene=scene,
                        objects=objects, goal=goal, instruction=instruction, subgoals=subgoals, facts=facts,
                        ambiguity=ambiguity,
                        max_steps=STEPS_PER_SUBGOAL * len(subgoals) + (ASK_STEPS if ambiguity else 0))


def _clutter(rng: np.random.Generator, drawer: SceneObject, k: int) -> list[SceneObject]:
    """``k`` distractor items: beside the cabinet (clear of the knob's path) or on its top."""
    pairs = pick_distractors(rng, k, FETCH_ITEMS, {drawer.name})
    hx, hy, hz = DRAWER.dims
    cx, cy = drawer.xy
    spots = [(cx + 0.03, cy - hy - 0.06), (cx + 0.03, cy + hy + 0.06), (cx + 0.04, cy), (cx - 0.03, cy - hy - 0.06),
             (cx - 0.03, cy + hy + 0.06)]
    chosen = rng.choice(len(spots), size=k, replace=False)
    out = []
    for (cat, colour), i in zip(pairs, chosen, strict=True):
        x, y = spots[int(i)]
        on_top = abs(y - cy) < 1e-9
        out.append(SceneObject(object_name(colour, cat), cat, colour, (float(x), float(y)),
                               float(np.deg2rad(rng.uniform(-10, 10))), "distractor",
                               extra={"on": drawer.name} if on_top else {}))
    return out


class OpenCloseDrawerEnv(FetchTableEnv):
    task_name = "open_close_drawer"
    camera_target = (-0.36, 0.0, 0.04)

    @classmethod
    def sample_script(cls, variant: str, seed: int) -> HiddenScript:
        return sample_drawer_script(variant, seed)

    def _initialize_episode(self, env_idx, options: dict):
        super()._initialize_episode(env_idx, options)
        for obj in self.hidden_script.objects:
            if obj.category == "drawer":
                art = self.actors[obj.name]
                q = np.array([[obj.extra.get("start_open", 0.0)]], dtype=np.float32)
                art.set_qpos(q)
                art.set_qvel(np.zeros_like(q))
            elif "on" in obj.extra:  # a distractor standing on a cabinet's top
                z = 2 * DRAWER.dims[2] + obj.spec.half_extents[2]
                self.actors[obj.name].set_pose(sapien.Pose(p=[obj.xy[0], obj.xy[1], z], q=yaw_quat(obj.yaw)))

    # ------------------------------------------------------------------ drawer state
    def drawer_opening(self, name: str) -> float:
        """How far drawer ``name`` is out (m): 0 shut, ``TRAVEL`` fully open."""
        return float(_np(self.actors[name].get_qpos()).reshape(-1)[0])

    def drawer_travel(self, name: str) -> float:
        """How far drawer ``name`` opens (m)."""
        return TRAVEL

    def knob_position(self, name: str) -> np.ndarray:
        """World position of drawer ``name``'s knob centre (it moves with the drawer)."""
        link = self.actors[name].links_map[f"{name}_drawer"]
        spec = drawer_spec(self.hidden_script.object(name).colour)
        local = sapien.Pose(p=[spec.outer[0] - spec.wall + spec.handle[0], 0.0, 0.0])
        return np.asarray((link.pose.sp * local).p, dtype=np.float64)

    def subgoal_done(self, sg: Subgoal) -> bool:
        if sg.relation == "open":
            return self.drawer_opening(sg.object) >= OPEN_FRACTION * TRAVEL
        if sg.relation == "closed":
            return self.drawer_opening(sg.object) <= CLOSED_TOLERANCE
        return super().subgoal_done(sg)


ENV = OpenCloseDrawerEnv
EXPERT = FetchDrawerExpert
