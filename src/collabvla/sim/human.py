"""The simulated human of Collab-Sim: answers questions from the episode's hidden script (paper Sec. 4).

It follows the policy-side ``Human`` protocol (``answer(question, image) -> str | None``, docs/architecture.md).
Answers come only from the script's facts, matched to the question's wording:

* "which ..." / "what ..." -> ``facts["which_object"]``
* "where ...", "on/in which ...", "which cloth/plate/basket" -> ``facts["where"]``
* "order" / "first" / "next" -> ``facts["order"]``
* a repeated failure ("twice", "again", "dropped", "fell", "slipped", "failed") -> a corrective hint for the
  item it names, from the script's subgoal for that item (``corrective_hint``): how to grasp it again and
  where it goes. Checked first: such a question may also say "which" or "where".

A question that matches none of them gets the fact that resolves the episode's ambiguity (what a helpful
person would say), or, in an unambiguous episode, the full goal. Pure Python.
"""

from __future__ import annotations

import re

from collabvla.sim.scripts import HiddenScript

REPEATED_FAILURE = re.compile(r"\b(twice|again|dropped|drops|fell|falls|slipped|slips|failed|fails)\b")
CORRECTIVE_HINT = "pick up the {item} again from straight above, at its middle, and keep the gripper closed"


def corrective_hint(item: str, target: str | None = None, relation: str | None = None) -> str:
    """What the human tells a robot that dropped ``item`` twice: how to grasp it again, and where it goes (the
    subgoal's ``relation`` and ``target``). The Context Reflection data uses the same words
    (``repeated_failure_tip``)."""
    hint = CORRECTIVE_HINT.format(item=item)
    if target and relation in ("on", "in", "near"):
        hint += f" until it is {relation} the {target}"
    return hint


class SimulatedHuman:
    """Answers from a hidden script. ``answer`` never looks at the image."""

    def __init__(self, script: HiddenScript) -> None:
        self.script = script
        self.questions: list[str] = []  # every question asked this episode, in order

    def answer(self, question: str, image=None) -> str | None:
        self.questions.append(question)
        q = question.lower()
        facts = self.script.facts
        if REPEATED_FAILURE.search(q):
            return self._corrective(q)
        if re.search(r"\bwhere\b|\b(on|in|onto|into) which\b|\bwhich (cloth|plate|basket)\b", q) \
                and "where" in facts:
            return facts["where"]
        if re.search(r"\border\b|\bfirst\b|\bnext\b", q) and "order" in facts:
            return facts["order"]
        if re.search(r"\bwhich\b|\bwhat\b", q) and "which_object" in facts:
            return facts["which_object"]
        if self.script.ambiguity is not None:
            return self.script.ambiguity.answer
        return self.script.goal

    def _corrective(self, question: str) -> str:
        """The corrective hint for the item a repeated-failure question names (by name, else by category;
        else the first subgoal's item)."""
        subgoals = self.script.subgoals
        words = set(re.findall(r"[a-z]+", question))
        named = [sg for sg in subgoals if sg.object.lower() in question]
        by_category = [sg for sg in subgoals if self.script.object(sg.object).category.lower() in words]
        sg = (named or by_category or subgoals)[0]
        return corrective_hint(sg.object, sg.target, sg.relation)
