"""Rationales: varied phrasings of the expert's plan, short, and never giving away an unanswered ambiguity."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.data.mixture import stage_dataset
from collabvla.data.rationales import hides_answer, rationale_for
from tests.data.scenes import scene_config, shared_scene_dataset


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    return stage_dataset(scene_config(), [shared_scene_dataset(tmp_path_factory)], 1, seed=1)


def test_many_phrasings_of_one_plan():
    rng = np.random.default_rng(0)
    texts = {
        rationale_for("pick up the red block", rng, "put it on the plate", "stack the blocks", 0, 2) for _ in range(200)
    }
    assert len(texts) >= 10
    assert all("pick up the red block" in t.lower() for t in texts)


def test_every_frame_gets_a_rationale_of_its_plan(stage1):
    for r in stage1.recipes:
        demo = stage1.demos[r.demo]
        if r.ask:
            continue
        plan = demo.plans[r.t + 1] if demo.ask[r.t] else demo.plans[r.t]
        assert plan.lower() in r.reflection.lower(), (plan, r.reflection)


def test_rationales_vary_across_the_dataset(stage1):
    templates = {
        r.reflection.lower().replace(stage1.demos[r.demo].plans[r.t].lower(), "{plan}")
        for r in stage1.recipes
        if not r.ask
    }
    assert len(templates) >= 8


def test_no_answer_before_the_question(stage1):
    """Before an ambiguous episode's ask event the reflection must not name the target the human will give."""
    checked = 0
    for r in stage1.recipes:
        demo = stage1.demos[r.demo]
        amb = demo.ambiguity
        if amb is None or not hides_answer(demo, r.t) or r.info["goal"] != "text_goal" or demo.ask[r.t]:
            continue
        if amb["kind"] == "where":
            assert amb["answer_object"] not in r.reflection, r.reflection
            checked += 1
    assert checked > 5


def test_reflections_restate_the_place_the_human_gave():
    from types import SimpleNamespace

    from collabvla.data.rationales import with_place

    answer = "the white drawer, the one on your left"
    hinted = SimpleNamespace(ambiguity={"answer_object": "white drawer", "answer": answer})
    assert with_place(hinted, "open the white drawer") == "open the white drawer on your left"
    assert with_place(hinted, "OK, the white drawer: open the white drawer.") == (
        "OK, the white drawer on your left: open the white drawer."  # once: the first mention
    )
    assert with_place(hinted, "open the white drawer on your left") == "open the white drawer on your left"
    assert with_place(hinted, "open the blue drawer") == "open the blue drawer"  # another object: nothing to add
    plain = SimpleNamespace(ambiguity={"answer_object": "white drawer", "answer": "the white drawer"})
    assert with_place(plain, "open the white drawer") == "open the white drawer"
    assert with_place(SimpleNamespace(ambiguity=None), "open the white drawer") == "open the white drawer"
