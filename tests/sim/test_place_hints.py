"""The simulated human's answers say where the meant object stands, and the misleading human names another one
(``collabvla.sim.scripts.with_place_hint`` / ``decoy_script``). Pure Python: scripts only, no simulator."""

from __future__ import annotations

import pytest

from collabvla.policy.human import make_human
from collabvla.sim.catalogue import SceneObject
from collabvla.sim.human import SimulatedHuman
from collabvla.sim.names import TASKS
from collabvla.sim.scripts import HINT_SEP, decoy_script, place_hint, with_place_hint
from collabvla.sim.tasks import family_module


def _obj(name: str, x: float, y: float) -> SceneObject:
    return SceneObject(name, "block", name.split()[0], (x, y))


def test_place_hint_reads_the_robots_left_and_right():
    # the robot stands at -x facing +x: its left is +y
    left, right, mid = _obj("red block", 0.0, 0.10), _obj("blue block", 0.0, -0.10), _obj("green block", 0.02, 0.0)
    assert place_hint(left, [left, right]) == "on your left"
    assert place_hint(right, [left, right]) == "on your right"
    assert place_hint(mid, [left, right, mid]) == "in the middle"
    near, far = _obj("red block", -0.15, 0.0), _obj("blue block", 0.05, 0.01)  # spread along the line of sight
    assert place_hint(near, [near, far]) == "nearest to you" and place_hint(far, [near, far]) == "furthest from you"
    assert place_hint(left, [left]) == ""


def _ambiguous(task: str, seed: int):
    return family_module(task).ENV.sample_script("ambiguous", seed)


@pytest.mark.parametrize("task", TASKS)
def test_hinted_answer_names_and_places_the_meant_object(task):
    for seed in range(6):
        raw = _ambiguous(task, seed)
        if raw.ambiguity is None:
            continue
        script = with_place_hint(raw)
        amb = script.ambiguity
        assert amb.answer.startswith(raw.ambiguity.answer + HINT_SEP)
        hint = amb.answer.split(HINT_SEP)[1]
        assert hint == place_hint(script.object(amb.answer_object), [script.object(c) for c in amb.candidates])
        assert raw.ambiguity.answer not in script.facts.values() and amb.answer in script.facts.values()
        assert SimulatedHuman(script).answer(amb.question) == amb.answer  # the human says the hinted answer
        assert with_place_hint(script) == script  # applied once


def test_drawer_hints_split_between_left_and_right():
    answers = [with_place_hint(_ambiguous("open_close_drawer", s)).ambiguity.answer for s in range(60)]
    left = sum(a.endswith("on your left") for a in answers)
    right = sum(a.endswith("on your right") for a in answers)
    assert left + right == 60 and 15 < left < 45


@pytest.mark.parametrize("task", TASKS)
def test_decoy_script_answers_for_another_candidate_only(task):
    for seed in range(6):
        script = with_place_hint(_ambiguous(task, seed))
        if script.ambiguity is None:
            continue
        decoy = decoy_script(script)
        amb, bad = script.ambiguity, decoy.ambiguity
        assert bad.answer_object != amb.answer_object and bad.answer_object in amb.candidates
        assert bad.answer_object in bad.answer and amb.answer_object not in bad.answer
        expected_hint = place_hint(decoy.object(bad.answer_object), [decoy.object(c) for c in bad.candidates])
        assert bad.answer.endswith(HINT_SEP + expected_hint)
        # what is scored stays the truth: subgoals, goal and instruction are untouched
        assert (decoy.subgoals, decoy.goal, decoy.instruction) == (script.subgoals, script.goal, script.instruction)
        assert SimulatedHuman(decoy).answer(amb.question) == bad.answer


def test_unambiguous_scripts_are_left_alone():
    script = family_module("put_spoon_on_cloth").ENV.sample_script("basic", 0)
    assert with_place_hint(script) is script and decoy_script(script) is script


def test_eval_misleading_human_uses_the_decoy():
    script = with_place_hint(_ambiguous("open_close_drawer", 3))
    human = make_human("misleading", script)
    assert human.answer(script.ambiguity.question) == decoy_script(script).ambiguity.answer
    honest = make_human("scripted", script)
    assert honest.answer(script.ambiguity.question) == script.ambiguity.answer
