"""The human's answer to a repeated failure: a corrective hint from the hidden script (issue #16 item 4)."""

from __future__ import annotations

from collabvla.policy.human import ScriptedHuman, make_human
from collabvla.sim.catalogue import SceneObject
from collabvla.sim.human import SimulatedHuman, corrective_hint
from collabvla.sim.scripts import Ambiguity, HiddenScript, Subgoal


def _script(ambiguity: Ambiguity | None = None) -> HiddenScript:
    """Two carrots to put on one plate, in order (a long-horizon script)."""
    objects = [
        SceneObject("red carrot", "carrot", "red", (0.0, 0.0), role="item"),
        SceneObject("purple carrot", "carrot", "purple", (0.0, 0.1), role="item"),
        SceneObject("white plate", "plate", "white", (0.1, 0.0), role="receptacle"),
    ]
    subgoals = [
        Subgoal("on", "red carrot", "white plate", "put the red carrot on the white plate"),
        Subgoal("on", "purple carrot", "white plate", "put the purple carrot on the white plate"),
    ]
    facts = {"order": "first the red carrot, then the purple carrot"}
    if ambiguity is not None:
        facts["which_object"] = ambiguity.answer
    return HiddenScript(
        "put_carrot_on_plate",
        "long_horizon",
        7,
        "panda",
        "a table",
        objects,
        "put the red carrot, then the purple carrot on the white plate",
        "put the carrots on the plate",
        subgoals,
        facts,
        ambiguity,
    )


def test_a_repeated_failure_gets_a_hint_for_the_item_it_names():
    human = SimulatedHuman(_script())
    second = corrective_hint("purple carrot", "white plate", "on")
    assert human.answer("I dropped the purple carrot twice. How should I grasp it?") == second
    assert "purple carrot" in second and "on the white plate" in second and "again" in second
    first = corrective_hint("red carrot", "white plate", "on")
    assert human.answer("The carrot fell again. How do I hold it?") == first  # the category: its first subgoal
    assert human.answer("I failed twice. Can you help?") == first  # nothing named: the first subgoal's item
    # other questions keep their answers from the script
    assert human.answer("Which carrot comes first?") == "first the red carrot, then the purple carrot"
    assert (
        corrective_hint("red ball") == "pick up the red ball again from straight above, at its middle, and keep "
        "the gripper closed"
    )


def test_the_wordings_reword_the_hint_and_nobody_answers_nothing():
    from collabvla.sim.paraphrase import heldout_hints

    amb = Ambiguity(
        "which", 0, "start", ["red carrot", "purple carrot"], "red carrot", "Which carrot?", "the red carrot"
    )
    script = _script(amb)
    question = "I dropped the purple carrot twice. How should I grasp it?"
    hint = corrective_hint("purple carrot", "white plate", "on")
    for kind in ("scripted", "misleading"):  # the training data's words (misleading lies about the ambiguity only)
        assert make_human(kind, script).answer(question) == hint, kind
    assert make_human("name", script).answer(question) == "purple carrot"
    held_out = heldout_hints(script.subgoals[1])
    drawn = {ScriptedHuman(script, wording="heldout").answer(question) for _ in range(2)}
    assert len(drawn) == 1 and drawn <= set(held_out)  # same episode, same words
    assert hint not in held_out and all("purple carrot" in h and "on the white plate" in h for h in held_out)
    assert make_human("none", script) is None
    human = ScriptedHuman(script, wording="name")
    assert human.answer("Which carrot should I pick up?") == "red carrot"  # the ambiguity is still reworded
    assert human.num_queries == 1
