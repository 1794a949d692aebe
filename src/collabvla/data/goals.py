"""Multimodal goals for the stage-1 pre-training data (paper Sec. 3.2, "Multimodal Goal Pre-training").

Three goal kinds, drawn per sample by the ratios in ``DataConfig`` (No-MG: text goals only):

* ``text_goal`` - the episode's instruction as it is;
* ``interleaved`` - Interleave-VLA style: object mentions in the instruction replaced by ``<image>`` marks
  (``prompts.GOAL_IMAGE_MARK``) whose images are crops of those objects, cut from the episode's first frame
  with the object boxes the simulator projected (``object_boxes``; a user's dataset may ship them in its
  ``meta/scripts`` sidecar). Without boxes or mentions the sample falls back to a text goal;
* ``goal_image`` - MDT / GR-MG style: a later frame of the same episode as the visual goal (the end of the
  current or a later subgoal, or the final frame), alone or after the instruction.

A goal that names or shows the object an ambiguous episode leaves open *resolves* the ambiguity: such a
sample needs no question and no human tip (``GoalChoice.resolves``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from PIL import Image

from collabvla.data.demos import Demo, ImageRef
from collabvla.prompts import GOAL_IMAGE_MARK

TEXT_GOAL, GOAL_IMAGE, INTERLEAVED = "text_goal", "goal_image", "interleaved"
GOAL_KINDS = (TEXT_GOAL, GOAL_IMAGE, INTERLEAVED)
MIN_CROP_SIDE = 3  # boxes thinner than this (pixels) are not usable crops

GOAL_IMAGE_TEMPLATES = (
    "{instruction} Goal image: " + GOAL_IMAGE_MARK,
    "{instruction} It should end like this: " + GOAL_IMAGE_MARK,
    "Make the scene look like this: " + GOAL_IMAGE_MARK,
    "Reach this state: " + GOAL_IMAGE_MARK,
    GOAL_IMAGE_MARK,
)


@dataclass(frozen=True)
class GoalChoice:
    """The goal of one sample: text (with ``<image>`` marks) and its images, in order."""

    kind: str
    text: str
    images: tuple[ImageRef, ...] = ()
    resolves: bool = False  # names / shows what an ambiguous instruction leaves out
    mentioned: tuple[str, ...] = ()  # interleaved: the object names replaced by crops, in order


# ---------------------------------------------------------------------------------------------- crops
def usable_box(box: tuple[int, int, int, int] | None, size: int) -> bool:
    if box is None:
        return False
    x0, y0, x1, y1 = (int(v) for v in box)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(size, x1), min(size, y1)
    return x1 - x0 >= MIN_CROP_SIDE and y1 - y0 >= MIN_CROP_SIDE


def crop_square(box: tuple[int, int, int, int], height: int, width: int, margin: int = 2) -> tuple[int, ...]:
    """The square pixel window (x0, y0, x1, y1) around ``box`` plus ``margin``, kept inside the image."""
    x0, y0, x1, y1 = (int(v) for v in box)
    side = min(max(x1 - x0, y1 - y0) + 2 * margin, height, width)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    left = int(np.clip(round(cx - side / 2), 0, width - side))
    top = int(np.clip(round(cy - side / 2), 0, height - side))
    return (left, top, left + side, top + side)


def object_crop(frame: np.ndarray, box: tuple[int, int, int, int], size: int) -> np.ndarray:
    """The object in ``box`` (x0, y0, x1, y1, exclusive ends) as a ``size`` x ``size`` uint8 image."""
    h, w = frame.shape[:2]
    x0, y0, x1, y1 = crop_square(box, h, w)
    patch = Image.fromarray(np.ascontiguousarray(frame[y0:y1, x0:x1]))
    return np.asarray(patch.resize((size, size), Image.BILINEAR))


# ---------------------------------------------------------------------------------------------- mentions
def find_mentions(text: str, names: list[str]) -> list[tuple[int, int, str]]:
    """Non-overlapping whole-word mentions of ``names`` in ``text`` (longest names first), in text order."""
    taken: list[tuple[int, int, str]] = []
    for name in sorted(set(names), key=len, reverse=True):
        for m in re.finditer(rf"(?<![\w-]){re.escape(name)}(?![\w-])", text, flags=re.IGNORECASE):
            if all(m.end() <= a or m.start() >= b for a, b, _ in taken):
                taken.append((m.start(), m.end(), name))
    return sorted(taken)


def interleave(text: str, mentions: list[tuple[int, int, str]]) -> str:
    """``text`` with each mention replaced by ``<image>`` (the article before it is kept: "the <image>")."""
    out, last = [], 0
    for start, end, _ in mentions:
        out += [text[last:start], GOAL_IMAGE_MARK]
        last = end
    out.append(text[last:])
    return "".join(out)


def first_box(demo: Demo, name: str) -> tuple[int, tuple[int, int, int, int]] | None:
    """The first frame where ``name`` has a usable box, and that box."""
    if demo.boxes is None:
        return None
    size = demo.frames.shape[1]
    for t, boxes in enumerate(demo.boxes):
        box = boxes.get(name)
        if usable_box(box, size):
            return t, tuple(int(v) for v in box)
    return None


# ---------------------------------------------------------------------------------------------- goals
def _answer_object(demo: Demo) -> str | None:
    amb = demo.ambiguity
    return amb.get("answer_object") if amb else None


def text_goal(demo: Demo) -> GoalChoice:
    return GoalChoice(TEXT_GOAL, demo.instruction)


def interleaved_goal(demo_index: int, demo: Demo, rng: np.random.Generator, mention_prob: float) -> GoalChoice | None:
    """The instruction with object mentions replaced by crops; None when no mentioned object has a box."""
    names = [o["name"] for o in demo.objects]
    mentions = [m for m in find_mentions(demo.instruction, names) if first_box(demo, m[2]) is not None]
    if not mentions:
        return None
    keep = [m for m in mentions if rng.random() < mention_prob] or [mentions[int(rng.integers(len(mentions)))]]
    images = []
    for _, _, name in keep:
        t, box = first_box(demo, name)  # type: ignore[misc]
        images.append(ImageRef(demo_index, t, box))
    mentioned = tuple(m[2] for m in keep)
    answer = _answer_object(demo)
    return GoalChoice(
        INTERLEAVED,
        interleave(demo.instruction, keep),
        tuple(images),
        resolves=answer is not None and answer in mentioned,
        mentioned=mentioned,
    )


def segment_ends(demo: Demo) -> list[int]:
    """The last frame of every subgoal segment (by ``subgoal_index``), in order; the final frame included."""
    sub = demo.subgoal_index
    ends = [t for t in range(demo.length - 1) if sub[t + 1] != sub[t]]
    return ends + [demo.length - 1]


def goal_image_goal(demo_index: int, demo: Demo, t: int, rng: np.random.Generator, final_prob: float) -> GoalChoice:
    """A later frame of the same episode as the goal: the final frame (``final_prob``) or a later segment end."""
    later = [e for e in segment_ends(demo) if e > t]
    if not later:
        goal_t = demo.length - 1
    elif rng.random() < final_prob:
        goal_t = later[-1]
    else:
        goal_t = int(later[int(rng.integers(len(later)))])
    template = GOAL_IMAGE_TEMPLATES[int(rng.integers(len(GOAL_IMAGE_TEMPLATES)))]
    text = template.format(instruction=demo.instruction)
    amb = demo.ambiguity
    resolves = False
    if amb is not None:
        in_segment = np.flatnonzero(demo.subgoal_index == int(amb.get("subgoal_index", 0)))
        resolves = len(in_segment) > 0 and goal_t >= int(in_segment[-1])  # shows the decided subgoal done
    return GoalChoice(GOAL_IMAGE, text, (ImageRef(demo_index, goal_t),), resolves=resolves)


def goal_ratios(ratios: dict[str, float], multimodal: bool) -> dict[str, float]:
    """The goal-kind ratios to use: the configured ones, or text goals only for No-MG."""
    if not multimodal:
        return {TEXT_GOAL: 1.0}
    bad = set(ratios) - set(GOAL_KINDS)
    if bad:
        raise ValueError(f"DataConfig.goal_ratios: unknown goal kinds {sorted(bad)}; valid: {GOAL_KINDS}")
    if any(v < 0 for v in ratios.values()) or sum(ratios.values()) <= 0:
        raise ValueError(f"DataConfig.goal_ratios: expected non-negative weights with a positive sum, got {ratios}")
    return dict(ratios)


def choose_goal(
    demo_index: int,
    demo: Demo,
    t: int,
    rng: np.random.Generator,
    ratios: dict[str, float],
    mention_prob: float = 0.75,
    final_prob: float = 0.5,
) -> GoalChoice:
    """Draw a goal kind by ``ratios`` and build it (falls back to a text goal where the kind is impossible)."""
    kinds = list(ratios)
    p = np.array([ratios[k] for k in kinds], dtype=np.float64)
    kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    if kind == INTERLEAVED:
        goal = interleaved_goal(demo_index, demo, rng, mention_prob)
        if goal is not None:
            return goal
    elif kind == GOAL_IMAGE:
        return goal_image_goal(demo_index, demo, t, rng, final_prob)
    return text_goal(demo)
