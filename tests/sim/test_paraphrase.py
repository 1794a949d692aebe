"""The paraphrasing human (``collabvla.sim.paraphrase``, ``--human paraphrase`` / ``name``): the same fact in
words training never uses. Pure Python: scripts only, no simulator."""

from __future__ import annotations

import numpy as np
import pytest

from collabvla.policy.human import HUMANS, make_human
from collabvla.sim.names import TASKS
from collabvla.sim.paraphrase import heldout_phrasings, paraphrase, training_phrasings
from collabvla.sim.scripts import HINT_SEP
from collabvla.sim.tasks import family_module


def _scripts(task: str, n: int = 12):
    cls = family_module(task).ENV
    return [s for s in (cls.sample_script("ambiguous", seed) for seed in range(n)) if s.ambiguity is not None]


def _tells_apart(script, text: str) -> bool:
    """``text`` names the meant object's colour or its place, and no other candidate's colour."""
    amb = script.ambiguity
    target = script.object(amb.answer_object)
    others = [script.object(n) for n in amb.candidates if n != amb.answer_object]
    words = text.lower().replace(",", " ").replace(".", " ").split()
    if any(o.colour in words for o in others):
        return False
    place = amb.answer.split(HINT_SEP)[1] if HINT_SEP in amb.answer else None
    return target.colour in words or any(
        w in text for w in ("on your left", "on your right", "in the middle", "nearest", "furthest")
    ) or (place is not None and place in text)


@pytest.mark.parametrize("task", TASKS)
def test_heldout_phrasings_never_repeat_a_training_phrasing_and_keep_the_fact(task):
    scripts = _scripts(task)
    assert scripts, task
    seen_training = set().union(*(training_phrasings(s) for s in scripts))
    for script in scripts:
        forms = heldout_phrasings(script)
        assert len(forms) >= 6, (task, forms)
        assert script.ambiguity.answer in training_phrasings(script)
        assert not set(forms) & seen_training, (task, set(forms) & seen_training)
        for text in forms:
            assert _tells_apart(script, text), (task, text)


def test_wordings_of_the_scripted_human():
    script = _scripts("put_carrot_on_plate")[0]
    amb = script.ambiguity
    rng = np.random.default_rng(0)
    assert paraphrase(script, amb.answer, "train", rng) == amb.answer
    assert paraphrase(script, amb.answer, "name", rng) == amb.answer_object
    drawn = {paraphrase(script, amb.answer, "heldout", rng) for _ in range(60)}
    assert len(drawn) >= 5 and drawn <= set(heldout_phrasings(script))
    assert paraphrase(script, script.goal, "heldout", rng) == script.goal  # not the ambiguity's answer: unchanged
    with pytest.raises(ValueError, match="wording"):
        paraphrase(script, amb.answer, "poetry", rng)


def test_make_human_builds_the_paraphrasing_humans_seeded_by_the_episode():
    assert {"paraphrase", "name"} <= set(HUMANS)
    script = _scripts("pick_item")[0]
    question = script.ambiguity.question
    a = [make_human("paraphrase", script).answer(question) for _ in range(2)]
    assert a[0] == a[1] and a[0] in heldout_phrasings(script)  # same episode, same words
    assert make_human("name", script).answer(question) == script.ambiguity.answer_object
    assert make_human("scripted", script).answer(question) == script.ambiguity.answer
