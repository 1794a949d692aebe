"""The Fetch expert narrows its opening beside a neighbour (a finger coming down beside a tower knocked it over)."""

from __future__ import annotations

import numpy as np

from collabvla.sim.experts_fetch import (
    FINGER_MARGIN,
    FINGER_RANGE,
    FINGER_THICKNESS,
    GRASP_MARGIN,
    GRIPPER_OPEN,
    FetchPickPlaceExpert,
)

BLOCK = (0.02, 0.02, 0.02)


class _Scene:
    """What ``grasp_opening`` reads of the env: the actors, their positions and their half sizes."""

    def __init__(self, objects: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]):
        self.objects = objects
        self.actors = dict.fromkeys(objects)

    def object_position(self, name):
        return np.array(self.objects[name][0])

    def half_extents(self, name):
        return np.array(self.objects[name][1])


def _opening(objects) -> float:
    expert = object.__new__(FetchPickPlaceExpert)
    expert.env = _Scene(objects)
    return expert.grasp_opening("item")


def _finger_offset(command: float) -> float:
    lo, hi = FINGER_RANGE
    return lo + (command + 1) / 2 * (hi - lo)


def test_open_as_usual_with_room_around():
    far = {"item": ((-0.4, 0.0, 0.02), BLOCK), "other": ((-0.4, 0.2, 0.02), BLOCK)}
    assert _opening(far) == GRIPPER_OPEN
    behind = {"item": ((-0.4, 0.0, 0.02), BLOCK), "other": ((-0.5, 0.03, 0.02), BLOCK)}  # clear of it along x
    assert _opening(behind) == GRIPPER_OPEN


def test_narrower_beside_a_tower_so_the_outer_face_clears_it():
    # seed 3 of stack_item / long_horizon: the next block 6.8 cm along y from a two-block tower
    scene = {"item": ((-0.373, 0.086, 0.02), BLOCK), "tower": ((-0.381, 0.018, 0.06), BLOCK)}
    command = _opening(scene)
    assert command < GRIPPER_OPEN
    outer_face = 0.086 - _finger_offset(command) - FINGER_THICKNESS
    np.testing.assert_allclose(outer_face - (0.018 + 0.02), FINGER_MARGIN, atol=1e-9)


def test_never_narrower_than_the_item_allows():
    crowded = {"item": ((-0.4, 0.0, 0.02), BLOCK), "other": ((-0.4, 0.041, 0.02), BLOCK)}
    np.testing.assert_allclose(_finger_offset(_opening(crowded)), 0.02 + GRASP_MARGIN, atol=1e-9)
