"""Free-form answers for the simulated human (paper Sec. 4: "brief, free-form hints"; issue #16 item 5).

The scripted human answers an ambiguity with one template ("the red carrot", "on the blue plate", optionally
", the one on your left"), and the demos record the same words, so a policy evaluated with it never hears wording
it was not trained on. ``paraphrase`` says the same fact in other words:

* ``"train"``: the script's own answer, the wording the training data holds;
* ``"heldout"``: one of ``HELDOUT_FORMS``, drawn by a seeded generator: the name with other words around it, the
  colour alone, a synonym of the category, another word order, the place alone, the category with the place.
  None of them is a training form (``training_phrasings``; tests/sim/test_paraphrase.py checks it);
* ``"name"``: the meant object's name alone ("red carrot"), no article, relation or place.

Each form names something that tells the meant object from the other candidates (its colour, which the
candidates never share, or its place among them). The corrective hint after a repeated failure
(``sim.human.corrective_hint``) is reworded the same way: ``"heldout"`` draws one of ``HELDOUT_HINT_FORMS`` (the
item, how to hold it, where it goes, in other words), ``"name"`` says the item's name alone. Answers to other
questions (the order of a long-horizon episode, the goal of an unambiguous one) are passed through unchanged.
Pure Python.
"""

from __future__ import annotations

import numpy as np

from collabvla.sim.human import corrective_hint
from collabvla.sim.scripts import HINT_SEP, HiddenScript, Subgoal, place_hint

WORDINGS: tuple[str, ...] = ("train", "heldout", "name")

# Other words for a category, as a person might say them (categories without one use the colour forms only).
SYNONYMS: dict[str, tuple[str, ...]] = {
    "carrot": ("veggie",),
    "eggplant": ("aubergine",),
    "spoon": ("utensil",),
    "block": ("cube",),
    "ball": ("sphere",),
    "cloth": ("towel", "rag"),
    "plate": ("dish",),
    "basket": ("bin",),
    "sponge": ("pad",),
    "drawer": ("compartment",),
}

# Held-out forms: {name}, {colour}, {category}, {synonym}, {place}. A form whose field is missing is skipped.
HELDOUT_FORMS: tuple[str, ...] = (
    "I mean the {name}.",
    "Go for the {name}, please.",
    "It's the {name} I want.",
    "the {colour} one",
    "Use the {colour} one.",
    "{colour}",
    "the {colour} {synonym}",
    "That {synonym}, the {colour} one.",
    "the {category} that is {colour}",
    "{colour}, the {category}",
    "the one {place}",
    "Take the {category} {place}.",
)


# Held-out forms of the corrective hint: {name} the dropped item, {goes} " It goes on the white plate." (or "").
HELDOUT_HINT_FORMS: tuple[str, ...] = (
    "Grab the {name} again from the top and hold it tight.{goes}",
    "Once more: the {name}, right in the middle, firm grip.{goes}",
    "Try the {name} again, straight down, and do not let go.{goes}",
)


def hinted_subgoal(script: HiddenScript, answer: str) -> Subgoal | None:
    """The subgoal whose corrective hint ``answer`` is (what the scripted human says after a repeated failure),
    or None when it is no such hint."""
    for sg in script.subgoals:
        if answer == corrective_hint(sg.object, sg.target, sg.relation):
            return sg
    return None


def heldout_hints(sg: Subgoal) -> list[str]:
    """The held-out forms of the corrective hint for ``sg``'s item, in ``HELDOUT_HINT_FORMS`` order."""
    goes = f" It goes {sg.relation} the {sg.target}." if sg.target and sg.relation in ("on", "in", "near") else ""
    return [form.format(name=sg.object, goes=goes) for form in HELDOUT_HINT_FORMS]


def training_phrasings(script: HiddenScript) -> set[str]:
    """Every way the training data words this script's answer: with and without its relation word ("on the",
    "in the", "near the") and its place hint, as the scripted human and the demos say it."""
    amb = script.ambiguity
    if amb is None:
        return set()
    name, answer = amb.answer_object, amb.answer.split(HINT_SEP)[0]
    heads = {answer, f"the {name}", *(f"{rel} the {name}" for rel in ("on", "in", "near", "onto", "into"))}
    hint = amb.answer.split(HINT_SEP)[1] if HINT_SEP in amb.answer else _place(script)
    return heads | ({f"{h}{HINT_SEP}{hint}" for h in heads} if hint else set())


def _place(script: HiddenScript) -> str:
    amb = script.ambiguity
    names = {o.name for o in script.objects}
    if amb is None or not {amb.answer_object, *amb.candidates} <= names:
        return ""
    return place_hint(script.object(amb.answer_object), [script.object(n) for n in amb.candidates])


def heldout_phrasings(script: HiddenScript) -> list[str]:
    """The held-out forms that this script's answer object fills in (every field known), in ``HELDOUT_FORMS``
    order."""
    amb = script.ambiguity
    if amb is None or amb.answer_object not in {o.name for o in script.objects}:
        return []
    target = script.object(amb.answer_object)
    fields = {"name": target.name, "colour": target.colour, "category": target.category, "place": _place(script)}
    out = []
    for form in HELDOUT_FORMS:
        for synonym in SYNONYMS.get(target.category, ()) if "{synonym}" in form else (None,):
            values = {**fields, "synonym": synonym}
            if all(values[k] for k in values if "{" + k + "}" in form):
                out.append(form.format(**values))
    return out


def paraphrase(script: HiddenScript, answer: str, wording: str, rng: np.random.Generator) -> str:
    """``answer`` (what the scripted human would say) in the ``wording`` asked for (see the module docstring);
    answers that are not the ambiguity's come back unchanged."""
    if wording not in WORDINGS:
        raise ValueError(f"wording: expected one of {WORDINGS}, got {wording!r}")
    amb = script.ambiguity
    hinted = hinted_subgoal(script, answer) if wording != "train" else None
    if hinted is not None:
        if wording == "name":
            return hinted.object
        forms = heldout_hints(hinted)
        return forms[int(rng.integers(len(forms)))]
    if wording == "train" or amb is None or answer != amb.answer:
        return answer
    if wording == "name":
        return amb.answer_object
    forms = heldout_phrasings(script)
    return forms[int(rng.integers(len(forms)))] if forms else amb.answer_object
