"""Reasoning augmentation: concise rationales attached to trajectory segments (paper Sec. 3.2).

Diffusion-VLA style: each manipulation sample's target text says what to do next and, where the hidden
script tells, why - built from the expert's plan string of the frame, the plan that follows it, and the
subgoal it serves. Many phrasings are drawn at random so that the model does not learn one template; all are
short (the tiny model decodes at most ``config.max_reflection_tokens`` = 32 tokens; tests check the length).
A user's dataset without plans gets rationales around its task string.
"""

from __future__ import annotations

import numpy as np

from collabvla.data.demos import Demo
from collabvla.data.phrasing import capitalise, clause, pick
from collabvla.sim.scripts import HINT_SEP

# {plan}: the current step; {next}: the step after it; {why}: the subgoal it serves; {i}/{n}: subgoal numbers
NOW_ONLY = (
    "{plan}.",
    "Next: {plan}.",
    "Now {plan}.",
    "I will {plan}.",
    "Step: {plan}.",
)
WITH_NEXT = (
    "{plan}, then {next}.",
    "First {plan}; then {next}.",
    "I will {plan}, then {next}.",
    "Now {plan}. Then: {next}.",
)
WITH_WHY = (
    "{plan}, because next I will {why}.",
    "To {why}, first {plan}.",
)
WITH_COUNT = (
    "Subgoal {i} of {n}: {plan}.",
    "Step {i} of {n}: {plan}.",
)
LAST = (
    "{plan}; that is the last step.",
    "Finally, {plan}.",
)


def rationale_for(
    plan: str,
    rng: np.random.Generator,
    next_plan: str | None = None,
    why: str | None = None,
    index: int | None = None,
    total: int | None = None,
    last: bool = False,
) -> str:
    """A short rationale for doing ``plan`` now, in one of several phrasings."""
    plan = clause(plan)
    groups = [NOW_ONLY]
    if next_plan and clause(next_plan) != plan:
        groups.append(WITH_NEXT)
    if why and clause(why) != plan:
        groups.append(WITH_WHY)
    if index is not None and total and total > 1:
        groups.append(WITH_COUNT)
    if last:
        groups.append(LAST)
    template = pick(rng, pick(rng, groups))
    text = template.format(
        plan=plan, next=clause(next_plan or ""), why=clause(why or ""), i=(index or 0) + 1, n=total or 1
    )
    return capitalise(text)


def frame_rationale(demo: Demo, t: int, rng: np.random.Generator, plan: str | None = None, reveal: bool = True) -> str:
    """The rationale of frame ``t`` of ``demo`` (``plan`` overrides the frame's own plan string).

    ``reveal=False`` (an ambiguous episode before its question is answered): only the current plan, never
    the subgoal or the next plan, which would give away what the instruction leaves open.
    """
    plan = plan if plan is not None else demo.plans[t]
    subgoals = demo.subgoals
    sub = demo.subgoal(t)
    later = [p for p in demo.plans[t + 1 :] if p != plan and not p.lower().startswith("ask ")]
    next_plan = later[0] if later else None
    i = int(demo.subgoal_index[t])
    last = bool(subgoals) and i == len(subgoals) - 1 and next_plan is None
    if not reveal:
        return rationale_for(plan, rng, None, None, i if subgoals else None, len(subgoals) or None)
    why = sub["text"] if sub is not None else None
    plan, next_plan, why = (None if x is None else with_place(demo, x) for x in (plan, next_plan, why))
    return rationale_for(plan, rng, next_plan, why, i if subgoals else None, len(subgoals) or None, last)


def hides_answer(demo: Demo, t: int) -> bool:
    """Frame ``t`` of an ambiguous episode comes at or before its ask event (the answer is not known yet)."""
    return demo.ambiguity is not None and any(u >= t for u in demo.ask_frames)


def with_place(demo: Demo, text: str) -> str:
    """``text`` with the object the demo's ambiguity meant followed by where the human said it stands ("open
    the white drawer" -> "open the white drawer on your left"), when the answer said so
    (``collabvla.sim.scripts.with_place_hint``). The reflection restates the hint, so the FiLM conditioning of
    the actions (eq. 5) carries the place as well as the name. Other texts come back unchanged."""
    amb = demo.ambiguity or {}
    name, answer = amb.get("answer_object"), str(amb.get("answer") or "")
    if not name or HINT_SEP not in answer:
        return text
    place = answer.split(HINT_SEP, 1)[1].strip()
    if not place or place in text:
        return text
    return text.replace(f"the {name}", f"the {name} {place}", 1)
