"""The experts' speed cap: a transit step moves at most ``max_speed`` metres, in the direction of the target."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.sim.experts import ScriptedExpert
from collabvla.sim.experts_fetch import FETCH_MAX_SPEED, FetchDrawerExpert, FetchPickPlaceExpert
from collabvla.sim.experts_panda import MAX_SPEED, PickPlaceExpert


def _expert(cls):
    return object.__new__(cls)  # compose_action reads only class attributes (no env needed)


@pytest.mark.parametrize(
    "cls, cap",
    [(PickPlaceExpert, MAX_SPEED), (FetchDrawerExpert, FETCH_MAX_SPEED), (FetchPickPlaceExpert, FETCH_MAX_SPEED)],
)
def test_capped_expert_caps_the_step_and_keeps_the_direction(cls, cap):
    expert = _expert(cls)
    assert expert.max_speed == cap == 0.03
    far = np.array([0.3, -0.4, 0.0])  # 0.5 m away
    a = expert.compose_action(far, -1.0)
    step = a[:3] * expert.action_scale
    np.testing.assert_allclose(np.linalg.norm(step), cap, rtol=1e-6)
    np.testing.assert_allclose(step / np.linalg.norm(step), far / np.linalg.norm(far), rtol=1e-6)
    assert a[3] == -1.0
    near = np.array([0.01, 0.0, -0.005])  # closer than one capped step: proportional, as before
    np.testing.assert_allclose(expert.compose_action(near, 1.0)[:3] * expert.action_scale, near, rtol=1e-6)


def test_uncapped_expert_is_bounded_only_by_the_action_range():
    class Uncapped(ScriptedExpert):
        pass

    expert = _expert(Uncapped)
    assert ScriptedExpert.max_speed is None and expert.max_speed is None
    np.testing.assert_allclose(expert.compose_action(np.array([0.3, -0.05, 0.0]), 1.0), [1.0, -0.5, 0.0, 1.0])
