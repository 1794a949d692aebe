"""The simulated human of Collab-Sim: answers questions from the episode's hidden script (paper Sec. 4).

It follows the policy-side ``Human`` protocol (``answer(question, image) -> str | None``, docs/architecture.md).
Answers come only from the script's facts, matched to the question's wording:

* "which ..." / "what ..." -> ``facts["which_object"]``
* "where ...", "on/in which ...", "which cloth/plate/basket" -> ``facts["where"]``
* "order" / "first" / "next" -> ``facts["order"]``

A question that matches none of them gets the fact that resolves the episode's ambiguity (what a helpful
person would say), or, in an unambiguous episode, the full goal. Pure Python.
"""

from __future__ import annotations

import re

from collabvla.sim.scripts import HiddenScript


class SimulatedHuman:
    """Answers from a hidden script. ``answer`` never looks at the image."""

    def __init__(self, script: HiddenScript) -> None:
        self.script = script
        self.questions: list[str] = []  # every question asked this episode, in order

    def answer(self, question: str, image=None) -> str | None:
        self.questions.append(question)
        q = question.lower()
        facts = self.script.facts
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
