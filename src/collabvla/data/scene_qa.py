"""General multimodal data from Collab-Sim scenes: question-answer and caption pairs (paper Sec. 3.4, stage 2).

Kept in the stage-2 mixture so that grounding is not forgotten while reflection is tuned. Questions and
answers come from simulator state, never from a model: colours and counts from the hidden script's objects,
left / right from the projected object boxes of the frame (image left/right, as the camera sees it), and what
is in the gripper from the expert's gripper command (closed while it carries the subgoal's item).

Sources: ``scene_qa`` (kinds ``colour``, ``count``, ``left_right``, ``gripper``) and ``caption``. The question
is the sample's goal text, the answer its reflection, ask 0. Actions: the frame's real action chunk (stage 2
does not train on actions; it keeps every sample a valid model input).
"""

from __future__ import annotations

import numpy as np

from collabvla.data.demos import Context, Demo, Recipe
from collabvla.data.goals import usable_box
from collabvla.data.phrasing import join_and, number_word, pick

QA_KINDS = ("colour", "count", "left_right", "gripper")
MIN_SEPARATION = 4  # pixels between box centres for a left/right answer
MAX_CAPTION_OBJECTS = 3  # captions name at most this many objects (reflections are short)

COLOUR_Q = ("What colour is the {cat}?", "Which colour does the {cat} have?", "The {cat} is what colour?")
COUNT_Q = ("How many {cat}s are there?", "How many {cat}s do you see?", "Count the {cat}s.")
SIDE_Q = ("Is the {a} left or right of the {b}?", "Is the {a} to the left or the right of the {b}?")
GRIPPER_Q = ("What is in the gripper?", "What is the robot holding?", "Is the gripper holding anything?")
CAPTION_Q = ("Describe the scene.", "What is on the table?", "Caption this image.", "What do you see?")


def visible_boxes(demo: Demo, t: int) -> dict[str, tuple[int, int, int, int]]:
    """The usable (in-frame, large enough) object boxes of frame ``t``, by object name."""
    if demo.boxes is None:
        return {}
    size = demo.frames.shape[1]
    return {k: b for k, b in demo.boxes[t].items() if usable_box(b, size)}


def _categories(demo: Demo) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for o in demo.objects:
        if o.get("category"):
            out.setdefault(o["category"], []).append(o)
    return out


def held_object(demo: Demo, t: int) -> str | None:
    """The item the robot holds at frame ``t`` (gripper closed on the subgoal's item), else None."""
    sg = demo.subgoal(t)
    if sg is None or not demo.gripper_closed(t) or sg.get("relation") in ("open", "closed"):
        return None
    return sg.get("object")


def question_answer(demo: Demo, t: int, kind: str, rng: np.random.Generator) -> tuple[str, str] | None:
    """One (question, answer) of ``kind`` about frame ``t``, or None when the scene does not allow it."""
    cats = _categories(demo)
    if not cats:
        return None
    if kind == "colour":
        single = [c for c, objs in cats.items() if len(objs) == 1 and objs[0].get("colour")]
        if not single:
            return None
        c = pick(rng, single)
        return pick(rng, COLOUR_Q).format(cat=c), cats[c][0]["colour"]
    if kind == "count":
        c = pick(rng, list(cats))
        n = len(cats[c])
        return pick(rng, COUNT_Q).format(cat=c), number_word(n)
    if kind == "left_right":
        vis = visible_boxes(demo, t)
        names = [o["name"] for o in demo.objects if o["name"] in vis]
        pairs = [
            (a, b)
            for a in names
            for b in names
            if a != b and abs((vis[a][0] + vis[a][2]) - (vis[b][0] + vis[b][2])) / 2 >= MIN_SEPARATION
        ]
        if not pairs:
            return None
        a, b = pick(rng, pairs)
        side = "left" if vis[a][0] + vis[a][2] < vis[b][0] + vis[b][2] else "right"
        return pick(rng, SIDE_Q).format(a=a, b=b), side
    if kind == "gripper":
        held = held_object(demo, t)
        q = pick(rng, GRIPPER_Q)
        if q.startswith("Is"):
            return q, f"yes, the {held}" if held else "no"
        return q, f"the {held}" if held else "nothing"
    raise ValueError(f"scene QA kind {kind!r} unknown; valid: {QA_KINDS}")


def caption(demo: Demo, t: int) -> str | None:
    """A caption from the script's objects and the gripper state: "a red block and a blue plate; ..."."""
    names = [o["name"] for o in demo.objects]
    if not names:
        return None
    shown = [f"a {n}" for n in names[:MAX_CAPTION_OBJECTS]]
    rest = len(names) - len(shown)
    tail = [f"{number_word(rest)} more objects" if rest > 1 else "one more object"] if rest else []
    parts = shown + tail
    listed = join_and(parts)
    held = held_object(demo, t)
    return f"{listed}; the {held} is in the gripper" if held else f"{listed} on the table"


def _candidates(ctx: Context) -> list[tuple[int, int]]:
    return [(d, t) for d, demo in enumerate(ctx.demos) if demo.objects for t in range(demo.length)]


def scene_qa_recipes(ctx: Context, n: int, rng: np.random.Generator) -> list[Recipe]:
    """``n`` scene-QA recipes (kinds drawn uniformly; a frame that does not allow a kind is redrawn)."""
    frames = _candidates(ctx)
    out: list[Recipe] = []
    if not frames:
        return out
    for _ in range(n):
        for _ in range(20):
            d, t = pick(rng, frames)
            kind = pick(rng, QA_KINDS)
            qa = question_answer(ctx.demos[d], t, kind, rng)
            if qa is not None:
                out.append(Recipe("scene_qa", d, t, qa[0], qa[1], 0, past=ctx.past(d, t), info={"kind": kind}))
                break
    return out


def caption_recipes(ctx: Context, n: int, rng: np.random.Generator) -> list[Recipe]:
    frames = _candidates(ctx)
    out: list[Recipe] = []
    for _ in range(n if frames else 0):
        d, t = pick(rng, frames)
        text = caption(ctx.demos[d], t)
        if text is not None:
            out.append(Recipe("caption", d, t, pick(rng, CAPTION_Q), text, 0, past=ctx.past(d, t)))
    return out
