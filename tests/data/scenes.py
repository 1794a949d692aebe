"""Simulator-free demos for the training-data tests: drawn pick-and-place episodes with real hidden scripts.

Each episode is what ``run_expert`` records for a Panda pick-and-place family, drawn instead of rendered: a
grey table, objects as filled boxes at their ``object_boxes``, a dark gripper square moving to the item
(plan "pick up the X", gripper open), closing, carrying it to the target ("put the X on the Y", closed), and
letting go. Variants: ``basic``; ``where`` (two receptacles of one category, the instruction leaves out
which, the expert asks after grasping); ``which`` (two items of one category, it asks at the start).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collabvla.data.lerobot_writer import LeRobotWriter, WriterConfig
from collabvla.sim.catalogue import COLOURS, SceneObject
from collabvla.sim.episode import EpisodeRecord, StepRecord
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal

SIZE = 32
ITEM = (5, 4)  # w, h of an item box (pixels)
PLATE = (9, 6)


def _rgb(colour: str) -> np.ndarray:
    return (np.asarray(COLOURS[colour][:3]) * 255).astype(np.uint8)


def _box(cx: int, cy: int, wh: tuple[int, int]) -> tuple[int, int, int, int]:
    return (cx - wh[0] // 2, cy - wh[1] // 2, cx - wh[0] // 2 + wh[0], cy - wh[1] // 2 + wh[1])


def make_scene_record(
    seed: int,
    variant: str = "basic",
    size: int = SIZE,
    family: str = "put_carrot_on_plate",
    success: bool = True,
    drops: int = 0,
    fault: str | None = None,
) -> EpisodeRecord:
    """One drawn episode; ``drops``: the item falls that many times on the way to the target, each time the
    gripper opens above where it fell and picks it up again (what ``run_expert(..., fault="drop2")`` records)."""
    rng = np.random.default_rng(seed)
    item_colours = ["yellow", "red", "orange", "purple"]
    plate_colours = ["pink", "white", "cyan", "yellow"]
    rng.shuffle(item_colours)
    rng.shuffle(plate_colours)
    s = size / SIZE
    objects = [
        SceneObject(f"{item_colours[0]} carrot", "carrot", item_colours[0], (0.0, 0.0), role="item"),
        SceneObject(f"{plate_colours[0]} plate", "plate", plate_colours[0], (0.1, 0.0), role="receptacle"),
    ]
    centres = {objects[0].name: (int(6 * s), int(8 * s)), objects[1].name: (int(24 * s), int(22 * s))}
    if variant == "where":
        objects.append(
            SceneObject(f"{plate_colours[1]} plate", "plate", plate_colours[1], (0.1, 0.1), role="receptacle")
        )
        centres[objects[2].name] = (int(8 * s), int(24 * s))
    if variant == "which":
        objects.append(SceneObject(f"{item_colours[1]} carrot", "carrot", item_colours[1], (0.0, 0.1), role="item"))
        centres[objects[2].name] = (int(20 * s), int(6 * s))
    item, target = objects[0].name, objects[1].name
    goal = f"put the {item} on the {target}"
    instruction = {"basic": goal, "where": f"put the {item} on the plate", "which": f"put the carrot on the {target}"}[
        variant
    ]
    ambiguity, facts = None, {}
    if variant == "where":
        q = f"Which plate should I put the {item} on: the {target} or {objects[2].name}?"
        ambiguity = Ambiguity("where", 0, "place", [target, objects[2].name], target, q, f"on the {target}")
        facts = {"where": f"on the {target}"}
    if variant == "which":
        q = f"Which carrot should I pick up: the {item} or {objects[2].name}?"
        ambiguity = Ambiguity("which", 0, "start", [item, objects[2].name], item, q, f"the {item}")
        facts = {"which_object": f"the {item}"}
    script = HiddenScript(
        family,
        variant,
        seed,
        "panda",
        "a table with " + ", ".join(o.name for o in objects),
        objects,
        goal,
        instruction,
        [Subgoal("on", item, target, goal)],
        facts,
        ambiguity,
    )
    # trajectory: (gripper xy, closed, plan, ask, failures of the subgoal so far, item xy)
    pick_plan, place_plan = f"pick up the {item}", goal
    start, at_item, at_target = np.array([16, 16]) * s, np.array(centres[item]), np.array(centres[target])
    path: list[tuple[np.ndarray, bool, str, bool, int, np.ndarray]] = []
    if variant == "which":
        path.append((start, False, "ask which carrot to pick up", True, 0, at_item))
    here, rest = start, at_item
    for attempt in range(drops + 1):
        for a in np.linspace(0, 1, 6):
            path.append((here + a * (rest - here), False, pick_plan, False, attempt, rest))
        path += [(rest, True, pick_plan, False, attempt, rest)] * 2
        if variant == "where" and attempt == 0:
            path.append((rest, True, "ask which plate to put the carrot on", True, attempt, rest))
        if attempt < drops:  # carried part of the way, then it falls; the robot notices and opens above it
            here = rest + 0.4 * (at_target - rest)
            path += [
                (rest + a * (here - rest), True, place_plan, False, attempt, rest + a * (here - rest))
                for a in (0.5, 1.0)
            ]
            rest = here + np.array([0.0, 3.0 * s])
            path.append((here, False, pick_plan, False, attempt + 1, rest))
            continue
        for a in np.linspace(0, 1, 7):
            at = rest + a * (at_target - rest)
            path.append((at, True, place_plan, False, attempt, at))
    path += [(at_target, False, place_plan, False, drops, at_target)] * 2
    table = np.full((size, size, 3), 120, np.uint8)
    table[:, :, 2] = 100
    steps = []
    for k, (g, closed, plan, ask, failures, item_at) in enumerate(path):
        image = table.copy()
        boxes = {}
        for o in objects:
            c = np.asarray(centres[o.name])
            if o.name == item:
                c = np.asarray(item_at).astype(int)
            b = _box(int(c[0]), int(c[1]), PLATE if o.category == "plate" else ITEM)
            image[max(0, b[1]) : b[3], max(0, b[0]) : b[2]] = _rgb(o.colour)
            boxes[o.name] = b
        gx, gy = int(g[0]), int(g[1])
        image[max(0, gy - 1) : gy + 1, max(0, gx - 1) : gx + 1] = 20
        nxt = path[min(k + 1, len(path) - 1)][0]
        move = (nxt - g) / (10 * s)
        action = np.array([move[0], move[1], 0.0, -1.0 if closed else 1.0], np.float32)
        proprio = np.array([g[0] / size, g[1] / size, float(closed), 0.0], np.float32)
        steps.append(
            StepRecord(
                image=image,
                proprio=proprio,
                action=action,
                plan=plan,
                subgoal_index=0,
                ask=ask,
                question=ambiguity.question if ask else None,
                answer=ambiguity.answer if ask else None,
                object_boxes=boxes,
                failures=failures,
            )
        )
    onsets = [k for k in range(1, len(path)) if path[k][4] > path[k - 1][4]]
    return EpisodeRecord(
        task=family,
        variant=variant if variant == "basic" else "ambiguous",
        seed=seed,
        instruction=instruction,
        script=script.to_dict(),
        steps=steps,
        success=success,
        subgoal_fraction=1.0 if success else 0.0,
        fault=fault or ("drop2" if drops else None),
        failures=[{"subgoal_index": 0, "attempt": n + 1, "object": item, "step": k} for n, k in enumerate(onsets)],
    )


def write_scene_dataset(
    root: Path,
    specs: list[tuple[int, str]],
    size: int = SIZE,
    failures: tuple[int, ...] = (),
    image_format: str = "png",
) -> Path:
    """A LeRobot dataset of ``make_scene_record(seed, variant)`` for each (seed, variant) in ``specs``."""
    writer = LeRobotWriter(root, WriterConfig(image_format=image_format))
    for seed, variant in specs:
        writer.add_episode(make_scene_record(seed, variant, size, success=seed not in failures))
    return root


SPECS: list[tuple[int, str]] = [(seed, v) for seed in range(6) for v in ("basic", "where", "which")]
FAILED_SEEDS = (3,)
# (seed, variant, drops): episodes with dropped items, re-grasped (two drops: a repeated failure; one: a retry)
DROP_SPECS: list[tuple[int, str, int]] = [
    (20, "basic", 2),
    (21, "where", 2),
    (22, "which", 2),
    (23, "basic", 1),
    (24, "basic", 2),
    (25, "where", 1),
]
_CACHE: dict[str, Path] = {}


def shared_scene_dataset(tmp_path_factory) -> Path:
    """The tests' standard dataset (18 drawn episodes, seed 3's failed), written once per test session."""
    if "scenes" not in _CACHE:
        root = tmp_path_factory.getbasetemp() / "data_scenes"
        _CACHE["scenes"] = write_scene_dataset(root, SPECS, failures=FAILED_SEEDS)
    return _CACHE["scenes"]


def shared_drop_dataset(tmp_path_factory) -> Path:
    """The episodes of ``DROP_SPECS`` (items dropped and re-grasped), written once per test session."""
    if "drops" not in _CACHE:
        root = tmp_path_factory.getbasetemp() / "data_drops"
        writer = LeRobotWriter(root, WriterConfig(image_format="png"))
        for seed, variant, drops in DROP_SPECS:
            writer.add_episode(make_scene_record(seed, variant, drops=drops))
        _CACHE["drops"] = root
    return _CACHE["drops"]


def scene_config(**overrides):
    """The tiny preset at the drawn episodes' sizes (32 px frames, proprio 4, action 4)."""
    from collabvla.config import CollabVLAConfig

    return CollabVLAConfig.preset("tiny", image_size=32, proprio_dim=4, **overrides)
