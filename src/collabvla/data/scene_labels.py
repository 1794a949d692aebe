"""Stage 0's corpus: what a pretrained VLM already knows about a scene, read from simulator state.

A real InternVL2.5 arrives knowing what objects look like, what colour they are and where they stand in an image;
a randomly initialised ``tiny`` backbone knows none of it. Stage 0 (``collabvla train --stage 0``, our addition,
docs/training.md) teaches it on Collab-Sim renderings, with labels that come only from simulator state — the
objects of the episode's scene and their boxes projected into each frame — never from the hidden script's goal,
answers or ambiguity:

* ``grounding``: "Where is the red block?" -> ``[[x0, y0, x1, y1]]``, the box in InternVL's grounding format
  (integers on a 0-999 scale of the image), and the reverse, "What is at [[...]]?" -> "the red block";
* ``scene_qa`` and ``caption``: colours, counts, left/right and the gripper's content (``scene_qa.py``);
* every sample also carries the [NOW] frame's objects (``Sample.objects``) for the dense ``LocalisationHead``.

The [PAST] frame is the frame itself and the proprioception is zero: stage 0 is about seeing.
"""

from __future__ import annotations

import numpy as np

from collabvla.data.demos import Context, Demo, Recipe
from collabvla.data.phrasing import pick
from collabvla.data.scene_qa import CAPTION_Q, QA_KINDS, caption, question_answer, visible_boxes
from collabvla.model.heads import LOCALISATION_CLASSES
from collabvla.sim.catalogue import COLOURS

COLOUR_CLASSES: tuple[str, ...] = tuple(COLOURS)  # LocalisationHead class slot i is COLOUR_CLASSES[i]
assert len(COLOUR_CLASSES) <= LOCALISATION_CLASSES
GROUNDING_SCALE = 1000  # InternVL's grounding boxes are integers in [0, 1000)
# How often each kind is drawn for a frame (a kind the frame does not allow falls back to the next one).
KIND_WEIGHTS = (("where", 0.35), ("what_at", 0.15), ("scene_qa", 0.35), ("caption", 0.15))
WHERE_Q = ("Where is the {name}?", "Find the {name}.", "Locate the {name}.")
WHAT_AT_Q = ("What is at {box}?", "Which object is at {box}?")


def frame_objects(demo: Demo, t: int) -> np.ndarray:
    """The [NOW] frame's objects as (M, 5) rows ``[cx, cy, w, h, colour class]`` (fractions of the image)."""
    size = float(demo.frames.shape[1])
    colours = {o["name"]: o.get("colour") for o in demo.objects}
    rows = []
    for name, (x0, y0, x1, y1) in visible_boxes(demo, t).items():
        colour = colours.get(name)
        if colour not in COLOUR_CLASSES:
            continue
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(size, x1), min(size, y1)
        rows.append([(x0 + x1) / 2 / size, (y0 + y1) / 2 / size, (x1 - x0) / size, (y1 - y0) / size,
                     COLOUR_CLASSES.index(colour)])
    return np.asarray(rows, np.float32).reshape(-1, 5)


def box_text(box: tuple[int, int, int, int], size: int) -> str:
    """``[[x0, y0, x1, y1]]`` on InternVL's 0-999 grounding scale for a pixel box of a ``size``-px frame."""
    x0, y0, x1, y1 = (min(GROUNDING_SCALE - 1, max(0, int(v * GROUNDING_SCALE / size))) for v in box)
    return f"[[{x0}, {y0}, {x1}, {y1}]]"


def _grounding(demo: Demo, t: int, kind: str, rng: np.random.Generator) -> tuple[str, str] | None:
    boxes = visible_boxes(demo, t)
    names = [o["name"] for o in demo.objects if o["name"] in boxes]
    if not names:
        return None
    name = names[int(rng.integers(len(names)))]
    text = box_text(boxes[name], demo.frames.shape[1])
    if kind == "where":
        return pick(rng, WHERE_Q).format(name=name), text
    return pick(rng, WHAT_AT_Q).format(box=text), f"the {name}"


def label(demo: Demo, t: int, kind: str, rng: np.random.Generator) -> tuple[str, str, str] | None:
    """(source, question, answer) of ``kind`` about frame ``t``, or None when the frame does not allow it."""
    if kind in ("where", "what_at"):
        qa = _grounding(demo, t, kind, rng)
        return None if qa is None else ("grounding", *qa)
    if kind == "scene_qa":
        qa = question_answer(demo, t, QA_KINDS[int(rng.integers(len(QA_KINDS)))], rng)
        return None if qa is None else ("scene_qa", *qa)
    if kind == "caption":
        text = caption(demo, t)
        return None if text is None else ("caption", pick(rng, CAPTION_Q), text)
    raise ValueError(f"stage-0 kind {kind!r} unknown; valid: {[k for k, _ in KIND_WEIGHTS]}")


def stage0_recipes(ctx: Context, rng: np.random.Generator) -> list[Recipe]:
    """One recipe per frame of every demo that has objects (failed demos too: seeing needs no success)."""
    kinds = [k for k, _ in KIND_WEIGHTS]
    weights = np.array([w for _, w in KIND_WEIGHTS], np.float64)
    out: list[Recipe] = []
    for d, demo in enumerate(ctx.demos):
        if not demo.objects:
            continue
        for t in range(demo.length):
            first = int(rng.choice(len(kinds), p=weights / weights.sum()))
            for kind in kinds[first:] + kinds[:first]:
                made = label(demo, t, kind, rng)
                if made is not None:
                    source, question, answer = made
                    out.append(Recipe(source, d, t, question, answer, 0, past=None, info={"kind": kind}))
                    break
    return out
